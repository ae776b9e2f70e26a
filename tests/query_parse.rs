//! Table tests of the query front end (`sdvsearch::query`): canonical forms, errors with
//! spans, bounds, and a deterministic garbage fuzz that must never panic.

use sdvsearch::query::{parse, parse_syntax, ErrorKind, Span, MAX_DEPTH, MAX_OPERANDS, MAX_QUERY_BYTES};

/// Input -> canonical fully parenthesised form of the checked query.
const CANONICAL: &[(&str, &str)] = &[
    // Operands: bare discrete and density get default comparisons.
    ("braking", "braking > 0.5"),
    ("BRAKING", "braking > 0.5"),
    ("pedestrian_density", "pedestrian_density >= 1"),
    // Aliases.
    ("4-way", "four_way > 0.5"),
    ("3-way", "three_way > 0.5"),
    ("blocked_by", "blocked_by > 0.5"),
    ("Blocked-By", "blocked_by > 0.5"),
    ("4-way and blocked-by", "(four_way > 0.5 AND blocked_by > 0.5)"),
    ("bb", "blocked_by > 0.5"),
    ("KL", "keeping_lane > 0.5"),
    ("veh >= 3", "vehicle_density >= 3"),
    // Comparisons.
    ("vehicle_density >= 5", "vehicle_density >= 5"),
    ("speed > 10", "speed > 10"),
    ("speed>10", "speed > 10"),
    ("speed <= 2.5", "speed <= 2.5"),
    ("braking > 0.8", "braking > 0.8"),
    ("braking < 0.2", "braking < 0.2"),
    ("pedestrian_density < 1", "pedestrian_density < 1"),
    ("pedestrian_density > 0.5", "pedestrian_density > 0.5"),
    ("braking >= 1", "braking >= 1"),
    ("braking > 0", "braking > 0"),
    // Boolean operators and precedence.
    ("braking AND stopped", "(braking > 0.5 AND stopped > 0.5)"),
    ("braking and stopped", "(braking > 0.5 AND stopped > 0.5)"),
    ("braking OR stopped", "(braking > 0.5 OR stopped > 0.5)"),
    ("NOT braking", "(NOT braking > 0.5)"),
    ("not not braking", "(NOT (NOT braking > 0.5))"),
    ("braking AND stopped OR parked", "((braking > 0.5 AND stopped > 0.5) OR parked > 0.5)"),
    ("braking OR stopped AND parked", "(braking > 0.5 OR (stopped > 0.5 AND parked > 0.5))"),
    ("braking AND (stopped OR parked)", "(braking > 0.5 AND (stopped > 0.5 OR parked > 0.5))"),
    ("braking AND stopped AND parked", "((braking > 0.5 AND stopped > 0.5) AND parked > 0.5)"),
    ("braking OR stopped OR parked", "((braking > 0.5 OR stopped > 0.5) OR parked > 0.5)"),
    ("NOT braking AND stopped", "((NOT braking > 0.5) AND stopped > 0.5)"),
    ("NOT (braking AND stopped)", "(NOT (braking > 0.5 AND stopped > 0.5))"),
    ("((braking))", "braking > 0.5"),
    // IN scoping: postfix, binds to the preceding operand or group, tighter than NOT.
    ("braking IN front", "(braking > 0.5 IN front)"),
    ("braking in FRONT", "(braking > 0.5 IN front)"),
    ("braking IN ahead", "(braking > 0.5 IN front)"),
    ("(blocked_by AND four_way) IN front", "((blocked_by > 0.5 AND four_way > 0.5) IN front)"),
    ("blocked_by AND four_way IN front", "(blocked_by > 0.5 AND (four_way > 0.5 IN front))"),
    ("NOT braking IN behind", "(NOT (braking > 0.5 IN behind))"),
    ("braking IN front IN around", "((braking > 0.5 IN front) IN around)"),
    ("vehicle_density >= 5 IN around", "(vehicle_density >= 5 IN around)"),
    ("speed > 10 IN crosswalk", "(speed > 10 IN crosswalk)"),
    ("braking IN full", "(braking > 0.5 IN full)"),
    // Region as an operand.
    ("intersection", "intersection"),
    ("NOT crosswalk", "(NOT crosswalk)"),
    ("braking_for AND intersection", "(braking_for > 0.5 AND intersection)"),
    ("intersection AND braking_for", "(intersection AND braking_for > 0.5)"),
    ("braking AND intersection AND stopped", "((braking > 0.5 AND intersection) AND stopped > 0.5)"),
    ("braking AND front AND intersection", "((braking > 0.5 AND front) AND intersection)"),
    ("braking OR intersection", "(braking > 0.5 OR intersection)"),
    ("front AND intersection", "(front AND intersection)"),
    ("intersection IN front", "(intersection IN front)"),
    ("intersection THEN braking", "(intersection THEN braking > 0.5)"),
    ("junction", "intersection"),
    ("(braking AND crosswalk) OR stopped", "((braking > 0.5 AND crosswalk) OR stopped > 0.5)"),
    // Whole-frame co-occurrence.
    ("stopped WHILE braking", "(stopped > 0.5 WHILE braking > 0.5)"),
    ("stopped WHILE braking THEN parked", "((stopped > 0.5 WHILE braking > 0.5) THEN parked > 0.5)"),
    ("stopped AND braking while parked", "((stopped > 0.5 AND braking > 0.5) WHILE parked > 0.5)"),
    // Temporal operators.
    ("braking FOR 2s", "(braking > 0.5 FOR 2s)"),
    ("braking for 500ms", "(braking > 0.5 FOR 500ms)"),
    ("braking FOR 1.5s", "(braking > 0.5 FOR 1500ms)"),
    ("braking FOR 2000MS", "(braking > 0.5 FOR 2s)"),
    ("NOT braking FOR 2s", "((NOT braking > 0.5) FOR 2s)"),
    ("braking AND stopped FOR 2s", "(braking > 0.5 AND (stopped > 0.5 FOR 2s))"),
    ("(braking AND stopped) FOR 2s", "((braking > 0.5 AND stopped > 0.5) FOR 2s)"),
    ("braking IN front FOR 3s", "((braking > 0.5 IN front) FOR 3s)"),
    ("braking THEN stopped WITHIN 5s", "(braking > 0.5 THEN stopped > 0.5 WITHIN 5s)"),
    ("braking THEN stopped", "(braking > 0.5 THEN stopped > 0.5)"),
    ("braking BEFORE stopped WITHIN 5s", "(braking > 0.5 BEFORE stopped > 0.5 WITHIN 5s)"),
    ("stopped after braking within 250ms", "(stopped > 0.5 AFTER braking > 0.5 WITHIN 250ms)"),
    ("braking DURING left_turn", "(braking > 0.5 DURING left_turn > 0.5)"),
    ("braking THEN stopped THEN parked", "((braking > 0.5 THEN stopped > 0.5) THEN parked > 0.5)"),
    ("braking AND stopped THEN parked", "((braking > 0.5 AND stopped > 0.5) THEN parked > 0.5)"),
    ("braking THEN stopped OR parked", "((braking > 0.5 THEN stopped > 0.5) OR parked > 0.5)"),
    (
        "braking THEN stopped WITHIN 5s OR parked",
        "((braking > 0.5 THEN stopped > 0.5 WITHIN 5s) OR parked > 0.5)",
    ),
    (
        "braking FOR 1s THEN stopped FOR 2s WITHIN 5s",
        "((braking > 0.5 FOR 1s) THEN (stopped > 0.5 FOR 2s) WITHIN 5s)",
    ),
    ("braking DURING left_turn THEN stopped", "((braking > 0.5 DURING left_turn > 0.5) THEN stopped > 0.5)"),
    (
        "(blocked_by AND 4-way) IN front FOR 2s THEN NOT stopped WITHIN 10s",
        "((((blocked_by > 0.5 AND four_way > 0.5) IN front) FOR 2s) THEN (NOT stopped > 0.5) WITHIN 10s)",
    ),
    // Whitespace is free.
    ("  braking\tAND\nstopped  ", "(braking > 0.5 AND stopped > 0.5)"),
];

#[test]
fn canonical_forms() {
    let mut failures = Vec::new();
    for &(input, want) in CANONICAL {
        if want.is_empty() {
            continue;
        }
        match parse(input) {
            Ok(q) if q.to_string() == want => {}
            Ok(q) => failures.push(format!("{input:?}\n   got  {q}\n   want {want}")),
            Err(e) => failures.push(format!("{input:?}\n   error {}", e.render(input))),
        }
    }
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n"));
}

/// The canonical form parses back to itself.
#[test]
fn canonical_form_round_trips() {
    for &(input, want) in CANONICAL {
        if want.is_empty() {
            continue;
        }
        let again = parse(want).unwrap_or_else(|e| panic!("{want:?}: {}", e.render(want)));
        assert_eq!(again.to_string(), want, "round trip of {input:?}");
    }
}

const EMPTY_HELP: &str = "write an attribute such as `braking`, or a combination like `braking AND four_way`";

/// Input -> (error kind, message, byte span `(start, end)`, help).
type ErrorCase = (&'static str, ErrorKind, &'static str, (usize, usize), Option<&'static str>);

const ERRORS: &[ErrorCase] = &[
    ("", ErrorKind::Empty, "empty query", (0, 0), Some(EMPTY_HELP)),
    ("   ", ErrorKind::Empty, "empty query", (0, 3), Some(EMPTY_HELP)),
    (
        "braking AND fourway",
        ErrorKind::UnknownName,
        "unknown attribute `fourway` at column 13",
        (12, 19),
        Some("did you mean `four_way`?"),
    ),
    (
        "brakng",
        ErrorKind::UnknownName,
        "unknown attribute `brakng` at column 1",
        (0, 6),
        Some("did you mean `braking`?"),
    ),
    (
        "braking AND intersecton",
        ErrorKind::UnknownName,
        "unknown attribute `intersecton` at column 13",
        (12, 23),
        Some("did you mean the region `intersection`?"),
    ),
    (
        "xyzzy_plugh_42",
        ErrorKind::UnknownName,
        "unknown attribute `xyzzy_plugh_42` at column 1",
        (0, 14),
        None,
    ),
    (
        "braking IN frnt",
        ErrorKind::UnknownRegion,
        "unknown region `frnt` at column 12",
        (11, 15),
        Some("did you mean `front`?"),
    ),
    (
        "braking IN four_way",
        ErrorKind::UnknownRegion,
        "`four_way` is an attribute, not a region (column 12)",
        (11, 19),
        Some("did you mean the region `intersection`? To require a four_way, write `... AND four_way`"),
    ),
    (
        "braking IN",
        ErrorKind::Syntax,
        "expected a region after `IN` at column 11, found the end of the query",
        (10, 10),
        Some("the regions are full, front, behind, around, intersection, crosswalk"),
    ),
    // Unbalanced parentheses.
    (
        "(braking AND stopped",
        ErrorKind::UnclosedParen,
        "unclosed `(` at column 1: expected `)` at column 21, found the end of the query",
        (0, 1),
        None,
    ),
    ("braking)", ErrorKind::UnmatchedParen, "unmatched `)` at column 8", (7, 8), None),
    ("(braking AND stopped))", ErrorKind::UnmatchedParen, "unmatched `)` at column 22", (21, 22), None),
    ("()", ErrorKind::Syntax, "expected an operand at column 2, found `)`", (1, 2), None),
    (
        "braking AND (stopped OR)",
        ErrorKind::Syntax,
        "expected an operand at column 24, found `)`",
        (23, 24),
        None,
    ),
    (
        "(braking stopped)",
        ErrorKind::Syntax,
        "expected `)` or an operator at column 10, found `stopped`",
        (9, 16),
        None,
    ),
    // Missing operands, trailing garbage.
    (
        "braking AND",
        ErrorKind::Syntax,
        "expected an operand at column 12, found the end of the query",
        (11, 11),
        None,
    ),
    ("AND braking", ErrorKind::Syntax, "expected an operand at column 1, found `AND`", (0, 3), None),
    (
        "braking OR OR stopped",
        ErrorKind::Syntax,
        "expected an operand at column 12, found `OR`",
        (11, 13),
        None,
    ),
    ("NOT", ErrorKind::Syntax, "expected an operand at column 4, found the end of the query", (3, 3), None),
    (
        "braking stopped",
        ErrorKind::Syntax,
        "expected an operator or the end of the query at column 9, found `stopped`",
        (8, 15),
        None,
    ),
    (
        "braking 5",
        ErrorKind::Syntax,
        "expected an operator or the end of the query at column 9, found `5`",
        (8, 9),
        None,
    ),
    (
        "braking FOR 2s FOR 3s",
        ErrorKind::Syntax,
        "expected an operator or the end of the query at column 16, found `FOR`",
        (15, 18),
        None,
    ),
    (
        "braking FOR 2s IN front",
        ErrorKind::Syntax,
        "expected an operator or the end of the query at column 16, found `IN`",
        (15, 17),
        None,
    ),
    ("5 < speed", ErrorKind::Syntax, "expected an operand at column 1, found `5`", (0, 1), None),
    // Characters.
    (
        "speed = 5",
        ErrorKind::UnexpectedChar,
        "unexpected character `=` at column 7",
        (6, 7),
        Some("comparisons are `>`, `>=`, `<` and `<=`"),
    ),
    (
        "braking && stopped",
        ErrorKind::UnexpectedChar,
        "unexpected character `&` at column 9",
        (8, 9),
        Some("write `AND`"),
    ),
    ("braking é", ErrorKind::UnexpectedChar, "unexpected character `é` at column 9", (8, 10), None),
    // Comparisons.
    (
        "speed",
        ErrorKind::BadComparison,
        "`speed` at column 1 needs a comparison",
        (0, 5),
        Some("compare it with a value in m/s, e.g. `speed > 10`"),
    ),
    (
        "braking AND velocity",
        ErrorKind::BadComparison,
        "`speed` at column 13 needs a comparison",
        (12, 20),
        Some("compare it with a value in m/s, e.g. `speed > 10`"),
    ),
    (
        "braking > 5",
        ErrorKind::BadComparison,
        "`braking` at column 1 is a probability; its threshold must be between 0 and 1, not 5",
        (0, 11),
        None,
    ),
    (
        "speed >",
        ErrorKind::Syntax,
        "expected a number after `>` at column 8, found the end of the query",
        (7, 7),
        None,
    ),
    (
        "speed > fast",
        ErrorKind::Syntax,
        "expected a number after `>` at column 9, found `fast`",
        (8, 12),
        None,
    ),
    (
        "speed > 10s",
        ErrorKind::Syntax,
        "expected a number after `>` at column 9, found `10s`",
        (8, 11),
        Some("compare with a number (`speed > 10`) and add `FOR 10s` to require it for that long"),
    ),
    (
        "speed > -1",
        ErrorKind::UnexpectedChar,
        "unexpected character `-` at column 9",
        (8, 9),
        Some("numbers cannot be negative"),
    ),
    (
        "intersection > 0.5",
        ErrorKind::BadComparison,
        "`intersection` is a region and cannot be compared (column 14)",
        (13, 14),
        Some("to scope a test to it, write `... IN intersection`"),
    ),
    // Durations.
    (
        "braking FOR 2",
        ErrorKind::Syntax,
        "expected a duration after `FOR` at column 13, found `2`",
        (12, 13),
        Some("add a unit: `2s` or `2ms`"),
    ),
    (
        "braking FOR 2m",
        ErrorKind::Syntax,
        "expected a duration after `FOR` at column 13, found `2m`",
        (12, 14),
        Some("durations are written like `2s`, `1.5s` or `500ms`"),
    ),
    (
        "braking FOR",
        ErrorKind::Syntax,
        "expected a duration after `FOR` at column 12, found the end of the query",
        (11, 11),
        Some("durations are written like `2s`, `1.5s` or `500ms`"),
    ),
    ("braking FOR 0s", ErrorKind::BadValue, "duration `0s` must be positive", (12, 14), None),
    (
        "braking FOR 0.5ms",
        ErrorKind::BadValue,
        "duration `0.5ms` is not a whole number of milliseconds",
        (12, 17),
        None,
    ),
    (
        "braking FOR 100000s",
        ErrorKind::BadValue,
        "duration `100000s` is too long; the limit is 86400s",
        (12, 19),
        None,
    ),
    (
        "braking THEN stopped within 5",
        ErrorKind::Syntax,
        "expected a duration after `WITHIN` at column 29, found `5`",
        (28, 29),
        Some("add a unit: `5s` or `5ms`"),
    ),
    (
        "braking DURING stopped WITHIN 5s",
        ErrorKind::Syntax,
        "`WITHIN` at column 24 does not apply to `DURING`",
        (23, 29),
        Some("`WITHIN` bounds the gap of `THEN`, `BEFORE` and `AFTER`"),
    ),
    (
        "braking WITHIN 5s",
        ErrorKind::Syntax,
        "expected an operator or the end of the query at column 9, found `WITHIN`",
        (8, 14),
        None,
    ),
    // Intent hints: a duration where a test's value goes, `AT` for `IN`.
    (
        "stopped > 5s",
        ErrorKind::Syntax,
        "expected a number after `>` at column 11, found `5s`",
        (10, 12),
        Some("to require it for that long, write `stopped FOR 5s`"),
    ),
    (
        "braking AT intersection",
        ErrorKind::Syntax,
        "expected an operator or the end of the query at column 9, found `AT`",
        (8, 10),
        Some("did you mean `IN`? (`AT` is not an operator)"),
    ),
    (
        "(braking at front)",
        ErrorKind::Syntax,
        "expected `)` or an operator at column 10, found `at`",
        (9, 11),
        Some("did you mean `IN`? (`at` is not an operator)"),
    ),
];

#[test]
fn errors() {
    let mut failures = Vec::new();
    for &(input, kind, message, (start, end), help) in ERRORS {
        match parse(input) {
            Ok(q) => failures.push(format!("{input:?}: parsed as {q}, want error {message:?}")),
            Err(e) => {
                let got = (e.kind, e.message.as_str(), e.span, e.help.as_deref());
                let want = (kind, message, Span::new(start, end), help);
                if got != want {
                    failures.push(format!("{input:?}\n   got  {got:?}\n   want {want:?}"));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn render_underlines_the_span() {
    let q = "braking AND fourway";
    let e = parse(q).unwrap_err();
    assert_eq!(
        e.render(q),
        "error: unknown attribute `fourway` at column 13\n\
         \x20 | braking AND fourway\n\
         \x20 |             ^^^^^^^\n\
         \x20 = help: did you mean `four_way`?\n"
    );
    // An error at the end of the query gets one caret past the last character.
    let q = "braking AND";
    assert_eq!(
        parse(q).unwrap_err().render(q),
        "error: expected an operand at column 12, found the end of the query\n\
         \x20 | braking AND\n\
         \x20 |            ^\n"
    );
    // Columns count characters, not bytes; control characters print as spaces.
    let q = "é\tAND fourway";
    let e = parse(q).unwrap_err();
    assert_eq!(e.kind, ErrorKind::UnexpectedChar);
    let q = "(stopped)\tAND fourway";
    assert_eq!(
        parse(q).unwrap_err().render(q),
        "error: unknown attribute `fourway` at column 15\n\
         \x20 | (stopped) AND fourway\n\
         \x20 |               ^^^^^^^\n\
         \x20 = help: did you mean `four_way`?\n"
    );
}

#[test]
fn a_density_joined_per_place_leaves_a_note() {
    let q = parse("stopped AND vehicle_density >= 5").unwrap();
    assert_eq!(q.notes.len(), 1, "{:?}", q.notes);
    assert_eq!(q.notes[0].span, Span::new(12, 32));
    assert!(q.notes[0].message.contains("WHILE"), "{}", q.notes[0].message);
    assert!(q.notes[0].render("stopped AND vehicle_density >= 5").contains("^^^^^^^^^^^^"));
    // Regions are composed per place, with no rewrite and no note.
    assert!(parse("braking_for AND intersection").unwrap().notes.is_empty());
    assert!(parse("stopped WHILE vehicle_density >= 5").unwrap().notes.is_empty());
}

#[test]
fn syntax_tree_before_the_check() {
    let e = parse_syntax("braking AND intersection").unwrap();
    assert_eq!(e.to_string(), "(braking AND intersection)");
    // Bare speed is a syntax-level operand; the check rejects it.
    assert_eq!(parse_syntax("speed").unwrap().to_string(), "speed");
}

#[test]
fn spans_cover_their_text() {
    use sdvsearch::query::ExprKind;
    let src = "NOT (braking IN front) AND speed > 10";
    let q = parse(src).unwrap();
    assert_eq!(q.expr.span, Span::new(0, src.len()));
    let ExprKind::And(a, b) = &q.expr.kind else { panic!("{}", q) };
    assert_eq!(&src[a.span.start..a.span.end], "NOT (braking IN front)");
    assert_eq!(&src[b.span.start..b.span.end], "speed > 10");
    let ExprKind::Not(inner) = &a.kind else { panic!() };
    assert_eq!(&src[inner.span.start..inner.span.end], "(braking IN front)");
    let ExprKind::In(leaf, region) = &inner.kind else { panic!() };
    assert_eq!(&src[leaf.span.start..leaf.span.end], "braking");
    assert_eq!(&src[region.span.start..region.span.end], "front");
}

#[test]
fn length_bound() {
    let ok = format!("braking{}", " ".repeat(MAX_QUERY_BYTES - 7));
    assert!(parse(&ok).is_ok());
    let long = format!("braking{}", " ".repeat(MAX_QUERY_BYTES - 6));
    let e = parse(&long).unwrap_err();
    assert_eq!(e.kind, ErrorKind::TooLong);
    assert_eq!(e.message, "query is 4097 bytes long; the limit is 4096");
    assert_eq!(e.span, Span::new(4096, 4097));
    // A multi-byte character straddling the limit: the span starts on a char boundary.
    let long = format!("{}é", " ".repeat(MAX_QUERY_BYTES - 1));
    assert_eq!(parse(&long).unwrap_err().span, Span::new(4095, 4097));
    e.render(&long);
}

#[test]
fn depth_bound() {
    let nested = |n: usize| format!("{}braking{}", "(".repeat(n), ")".repeat(n));
    assert!(parse(&nested(MAX_DEPTH)).is_ok());
    let e = parse(&nested(MAX_DEPTH + 1)).unwrap_err();
    assert_eq!(e.kind, ErrorKind::TooDeep);
    assert_eq!(e.message, "query nests deeper than 64 levels at column 65");
    assert_eq!(e.span, Span::new(64, 65));
    // Far too deep: still an error, not a stack overflow.
    assert_eq!(parse(&"(".repeat(4000)).unwrap_err().kind, ErrorKind::TooDeep);
    assert_eq!(parse(&"NOT ".repeat(1000)).unwrap_err().kind, ErrorKind::TooDeep);
    assert_eq!(parse(&format!("braking{}", " IN front".repeat(400))).unwrap_err().kind, ErrorKind::TooDeep);
    assert!(parse(&format!("{}braking", "NOT ".repeat(MAX_DEPTH))).is_ok());
}

#[test]
fn operand_bound() {
    let chain = |n: usize| vec!["b"; n].join(" OR ");
    assert!(parse(&chain(MAX_OPERANDS)).is_ok());
    let e = parse(&chain(MAX_OPERANDS + 1)).unwrap_err();
    assert_eq!(e.kind, ErrorKind::TooManyOperands);
    assert_eq!(e.message, "query has more than 256 operands (column 1281)");
    assert_eq!(e.span, Span::new(1280, 1281));
}

/// xorshift64*: a small deterministic generator for the fuzz tests.
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Parses `input` and exercises everything that consumes the result; panics only on bugs.
fn exercise(input: &str) {
    match parse(input) {
        Ok(q) => {
            let shown = q.to_string();
            assert!(!shown.is_empty());
            for note in &q.notes {
                note.render(input);
            }
        }
        Err(e) => {
            assert!(e.span.start <= e.span.end && e.span.end <= input.len(), "{input:?}: {e:?}");
            assert!(input.is_char_boundary(e.span.start) && input.is_char_boundary(e.span.end));
            let r = e.render(input);
            assert!(r.starts_with("error: "));
        }
    }
}

#[test]
fn garbage_never_panics() {
    const PIECES: &[&str] = &[
        "braking", "speed", "4-way", "blocked_by", "intersection", "front", "fourway", "AND", "OR", "NOT",
        "IN", "FOR", "THEN", "BEFORE", "AFTER", "WITHIN", "DURING", "(", ")", ">", ">=", "<", "<=", "=", "0.8",
        "5", "2s", "500ms", "1.5", "0s", "-", ".", " ", "  ", "\t", "\n", "é", "🚗", "\u{0}", "x", "_", "99999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999999s",
    ];
    let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
    for _ in 0..20_000 {
        let n = rng.below(24);
        let mut s = String::new();
        for _ in 0..n {
            if rng.below(4) == 0 {
                // A raw random char, any plane.
                let c = char::from_u32(rng.below(0x11_0000) as u32).unwrap_or('?');
                s.push(c);
            } else {
                s.push_str(PIECES[rng.below(PIECES.len())]);
                if rng.below(2) == 0 {
                    s.push(' ');
                }
            }
        }
        exercise(&s);
    }
    // Random printable ASCII.
    for _ in 0..5_000 {
        let n = rng.below(40);
        let s: String = (0..n).map(|_| (b' ' + rng.below(95) as u8) as char).collect();
        exercise(&s);
    }
}

#[test]
fn truncations_never_panic() {
    for &(input, _) in CANONICAL {
        for (i, _) in input.char_indices() {
            exercise(&input[..i]);
            exercise(&input[i..]);
        }
    }
    for &(input, ..) in ERRORS {
        for (i, _) in input.char_indices() {
            exercise(&input[..i]);
        }
    }
    // Long inputs near every bound.
    exercise(&"(".repeat(5000));
    exercise(&")".repeat(4096));
    exercise(&"braking AND ".repeat(400));
    exercise(&"braking FOR 1s THEN ".repeat(100));
    exercise(&"é".repeat(2049));
}
