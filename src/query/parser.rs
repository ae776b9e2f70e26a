//! Recursive-descent parser: tokens to an unchecked [`Expr`]. See `GRAMMAR.md`.

use super::error::{column, ErrorKind, QueryError};
use super::lexer::{lex, Keyword, TokKind, Token};
use super::{
    Duration, Expr, ExprKind, Region, RegionRef, SeqOp, Span, MAX_DEPTH, MAX_DURATION_MS, MAX_OPERANDS,
    MAX_QUERY_BYTES,
};
use crate::labels::Attribute;

/// Lexes and parses `src` without the semantic check: bare attributes keep `cmp: None`
/// and region operands of `AND` are not rewritten.
pub fn parse_syntax(src: &str) -> Result<Expr, QueryError> {
    if src.len() > MAX_QUERY_BYTES {
        let mut start = MAX_QUERY_BYTES;
        while !src.is_char_boundary(start) {
            start -= 1;
        }
        return Err(QueryError::new(
            ErrorKind::TooLong,
            Span::new(start, src.len()),
            format!("query is {} bytes long; the limit is {MAX_QUERY_BYTES}", src.len()),
        ));
    }
    let toks = lex(src)?;
    if toks[0].kind == TokKind::Eof {
        return Err(QueryError::new(ErrorKind::Empty, Span::new(0, src.len()), "empty query").with_help(
            "write an attribute such as `braking`, or a combination like `braking AND four_way`",
        ));
    }
    let mut p = Parser { src, toks, pos: 0, depth: 0, operands: 0 };
    let expr = p.expr()?;
    let t = p.peek();
    match t.kind {
        TokKind::Eof => Ok(expr),
        TokKind::RParen => Err(QueryError::new(
            ErrorKind::UnmatchedParen,
            t.span,
            format!("unmatched `)` at column {}", p.col(t.span)),
        )),
        _ => {
            let err = p.expected("an operator or the end of the query", t);
            Err(match operator_hint(p.text(t.span)) {
                Some(help) => err.with_help(help),
                None => err,
            })
        }
    }
}

/// The operator a word where one is expected probably meant: `AT` and the like for `IN`.
fn operator_hint(word: &str) -> Option<String> {
    match word.to_ascii_lowercase().as_str() {
        "at" | "inside" | "on" => Some(format!("did you mean `IN`? (`{word}` is not an operator)")),
        _ => None,
    }
}

struct Parser<'a> {
    src: &'a str,
    toks: Vec<Token>,
    pos: usize,
    depth: usize,
    operands: usize,
}

impl Parser<'_> {
    fn peek(&self) -> Token {
        self.toks[self.pos.min(self.toks.len() - 1)]
    }

    fn bump(&mut self) -> Token {
        let t = self.peek();
        if t.kind != TokKind::Eof {
            self.pos += 1;
        }
        t
    }

    fn eat_kw(&mut self, kw: Keyword) -> Option<Token> {
        let t = self.peek();
        (t.kind == TokKind::Kw(kw)).then(|| self.bump())
    }

    fn text(&self, span: Span) -> &str {
        &self.src[span.start..span.end]
    }

    fn col(&self, span: Span) -> usize {
        column(self.src, span.start)
    }

    fn describe(&self, t: Token) -> String {
        match t.kind {
            TokKind::Eof => "the end of the query".to_string(),
            _ => format!("`{}`", self.text(t.span)),
        }
    }

    fn expected(&self, what: &str, t: Token) -> QueryError {
        QueryError::new(
            ErrorKind::Syntax,
            t.span,
            format!("expected {what} at column {}, found {}", self.col(t.span), self.describe(t)),
        )
    }

    fn enter(&mut self, levels: usize, span: Span) -> Result<(), QueryError> {
        self.depth += levels;
        if self.depth > MAX_DEPTH {
            return Err(QueryError::new(
                ErrorKind::TooDeep,
                span,
                format!("query nests deeper than {MAX_DEPTH} levels at column {}", self.col(span)),
            ));
        }
        Ok(())
    }

    fn expr(&mut self) -> Result<Expr, QueryError> {
        self.or_expr()
    }

    fn or_expr(&mut self) -> Result<Expr, QueryError> {
        let mut lhs = self.seq_expr()?;
        while self.eat_kw(Keyword::Or).is_some() {
            let rhs = self.seq_expr()?;
            let span = lhs.span.to(rhs.span);
            lhs = Expr::new(ExprKind::Or(Box::new(lhs), Box::new(rhs)), span);
        }
        Ok(lhs)
    }

    fn seq_expr(&mut self) -> Result<Expr, QueryError> {
        let mut lhs = self.while_expr()?;
        loop {
            let op = match self.peek().kind {
                TokKind::Kw(Keyword::Then) => Some(SeqOp::Then),
                TokKind::Kw(Keyword::Before) => Some(SeqOp::Before),
                TokKind::Kw(Keyword::After) => Some(SeqOp::After),
                TokKind::Kw(Keyword::During) => None,
                _ => return Ok(lhs),
            };
            self.bump();
            let rhs = self.while_expr()?;
            let mut span = lhs.span.to(rhs.span);
            let (lhs_box, rhs_box) = (Box::new(lhs), Box::new(rhs));
            lhs = match op {
                Some(op) => {
                    let within = match self.eat_kw(Keyword::Within) {
                        Some(kw) => {
                            let (d, dspan) = self.duration(kw)?;
                            span = span.to(dspan);
                            Some(d)
                        }
                        None => None,
                    };
                    Expr::new(ExprKind::Seq { op, lhs: lhs_box, rhs: rhs_box, within }, span)
                }
                None => {
                    if let Some(kw) = self.eat_kw(Keyword::Within) {
                        return Err(QueryError::new(
                            ErrorKind::Syntax,
                            kw.span,
                            format!("`WITHIN` at column {} does not apply to `DURING`", self.col(kw.span)),
                        )
                        .with_help("`WITHIN` bounds the gap of `THEN`, `BEFORE` and `AFTER`"));
                    }
                    Expr::new(ExprKind::During(lhs_box, rhs_box), span)
                }
            };
        }
    }

    /// `a WHILE b`: both hold in the same frame, each at its own place.
    fn while_expr(&mut self) -> Result<Expr, QueryError> {
        let mut lhs = self.and_expr()?;
        while self.eat_kw(Keyword::While).is_some() {
            let rhs = self.and_expr()?;
            let span = lhs.span.to(rhs.span);
            lhs = Expr::new(ExprKind::While(Box::new(lhs), Box::new(rhs)), span);
        }
        Ok(lhs)
    }

    fn and_expr(&mut self) -> Result<Expr, QueryError> {
        let mut lhs = self.for_expr()?;
        while self.eat_kw(Keyword::And).is_some() {
            let rhs = self.for_expr()?;
            let span = lhs.span.to(rhs.span);
            lhs = Expr::new(ExprKind::And(Box::new(lhs), Box::new(rhs)), span);
        }
        Ok(lhs)
    }

    fn for_expr(&mut self) -> Result<Expr, QueryError> {
        let e = self.not_expr()?;
        match self.eat_kw(Keyword::For) {
            Some(kw) => {
                let (d, dspan) = self.duration(kw)?;
                let span = e.span.to(dspan);
                Ok(Expr::new(ExprKind::For(Box::new(e), d), span))
            }
            None => Ok(e),
        }
    }

    fn not_expr(&mut self) -> Result<Expr, QueryError> {
        let mut nots = Vec::new();
        while let Some(kw) = self.eat_kw(Keyword::Not) {
            self.enter(1, kw.span)?;
            nots.push(kw.span);
        }
        let mut e = self.in_expr()?;
        self.depth -= nots.len();
        for span in nots.into_iter().rev() {
            let span = span.to(e.span);
            e = Expr::new(ExprKind::Not(Box::new(e)), span);
        }
        Ok(e)
    }

    fn in_expr(&mut self) -> Result<Expr, QueryError> {
        let mut e = self.primary()?;
        let mut levels = 0;
        while let Some(kw) = self.eat_kw(Keyword::In) {
            self.enter(1, kw.span)?;
            levels += 1;
            let region = self.region_after_in()?;
            let span = e.span.to(region.span);
            e = Expr::new(ExprKind::In(Box::new(e), region), span);
        }
        self.depth -= levels;
        Ok(e)
    }

    fn region_after_in(&mut self) -> Result<RegionRef, QueryError> {
        let t = self.peek();
        if t.kind != TokKind::Word {
            return Err(self.expected("a region after `IN`", t).with_help(region_list()));
        }
        self.bump();
        let name = self.text(t.span);
        if let Some(region) = Region::parse(name) {
            return Ok(RegionRef { region, span: t.span });
        }
        if let Some(attr) = Attribute::parse(name) {
            let err = QueryError::new(
                ErrorKind::UnknownRegion,
                t.span,
                format!("`{name}` is an attribute, not a region (column {})", self.col(t.span)),
            );
            return Err(match attr {
                Attribute::ThreeWay | Attribute::FourWay => err.with_help(format!(
                    "did you mean the region `intersection`? To require a {attr}, write `... AND {attr}`"
                )),
                _ => err.with_help(region_list()),
            });
        }
        let err = QueryError::new(
            ErrorKind::UnknownRegion,
            t.span,
            format!("unknown region `{name}` at column {}", self.col(t.span)),
        );
        Err(match Region::nearest_name(name) {
            Some(s) => err.with_help(format!("did you mean `{s}`?")),
            None => err.with_help(region_list()),
        })
    }

    /// A duration token after `kw` (`FOR` or `WITHIN`).
    fn duration(&mut self, kw: Token) -> Result<(Duration, Span), QueryError> {
        let t = self.peek();
        let kwtext = self.text(kw.span).to_ascii_uppercase();
        let ms = match t.kind {
            TokKind::Duration(ms) => ms,
            TokKind::Number(_) => {
                let n = self.text(t.span);
                return Err(self
                    .expected(&format!("a duration after `{kwtext}`"), t)
                    .with_help(format!("add a unit: `{n}s` or `{n}ms`")));
            }
            _ => {
                return Err(self
                    .expected(&format!("a duration after `{kwtext}`"), t)
                    .with_help("durations are written like `2s`, `1.5s` or `500ms`"))
            }
        };
        self.bump();
        let bad = |msg: String| QueryError::new(ErrorKind::BadValue, t.span, msg);
        let text = self.text(t.span);
        if !ms.is_finite() || ms > MAX_DURATION_MS as f64 {
            return Err(bad(format!(
                "duration `{text}` is too long; the limit is {}s",
                MAX_DURATION_MS / 1000
            )));
        }
        if (ms - ms.round()).abs() > 1e-6 {
            return Err(bad(format!("duration `{text}` is not a whole number of milliseconds")));
        }
        let millis = ms.round() as u64;
        if millis == 0 {
            return Err(bad(format!("duration `{text}` must be positive")));
        }
        Ok((Duration { millis }, t.span))
    }

    fn primary(&mut self) -> Result<Expr, QueryError> {
        let t = self.peek();
        match t.kind {
            TokKind::LParen => {
                self.bump();
                self.enter(1, t.span)?;
                let inner = self.expr()?;
                self.depth -= 1;
                let close = self.peek();
                match close.kind {
                    TokKind::RParen => {
                        self.bump();
                        Ok(Expr::new(inner.kind, t.span.to(close.span)))
                    }
                    TokKind::Eof => Err(QueryError::new(
                        ErrorKind::UnclosedParen,
                        t.span,
                        format!(
                            "unclosed `(` at column {}: expected `)` at column {}, found the end of the query",
                            self.col(t.span),
                            self.col(close.span)
                        ),
                    )),
                    _ => {
                        let err = self.expected("`)` or an operator", close);
                        Err(match operator_hint(self.text(close.span)) {
                            Some(help) => err.with_help(help),
                            None => err,
                        })
                    }
                }
            }
            TokKind::Word => {
                self.bump();
                self.operands += 1;
                if self.operands > MAX_OPERANDS {
                    return Err(QueryError::new(
                        ErrorKind::TooManyOperands,
                        t.span,
                        format!("query has more than {MAX_OPERANDS} operands (column {})", self.col(t.span)),
                    ));
                }
                self.operand(t)
            }
            _ => Err(self.expected("an operand", t)),
        }
    }

    fn operand(&mut self, t: Token) -> Result<Expr, QueryError> {
        let src = self.src;
        let name = &src[t.span.start..t.span.end];
        if let Some(attr) = Attribute::parse(name) {
            let cmp_tok = self.peek();
            let TokKind::Cmp(op) = cmp_tok.kind else {
                return Ok(Expr::new(ExprKind::Attr { attr, cmp: None }, t.span));
            };
            self.bump();
            let n = self.peek();
            let TokKind::Number(value) = n.kind else {
                let err = self.expected(&format!("a number after `{}`", op.symbol()), n);
                if let TokKind::Duration(_) = n.kind {
                    // `stopped > 5s`: a duration is a test's length, not its value.
                    let d = self.text(n.span);
                    return Err(err.with_help(if attr.kind() == crate::labels::AttributeKind::Discrete {
                        format!("to require it for that long, write `{name} FOR {d}`")
                    } else {
                        format!("compare with a number (`{name} {} 10`) and add `FOR {d}` to require it for that long", op.symbol())
                    }));
                }
                return Err(err);
            };
            self.bump();
            if !value.is_finite() {
                return Err(QueryError::new(
                    ErrorKind::BadValue,
                    n.span,
                    format!("number at column {} is too large", self.col(n.span)),
                ));
            }
            let cmp = super::Comparison { op, value, implicit: false };
            return Ok(Expr::new(ExprKind::Attr { attr, cmp: Some(cmp) }, t.span.to(n.span)));
        }
        if let Some(region) = Region::parse(name) {
            let next = self.peek();
            if let TokKind::Cmp(_) = next.kind {
                return Err(QueryError::new(
                    ErrorKind::BadComparison,
                    next.span,
                    format!("`{region}` is a region and cannot be compared (column {})", self.col(next.span)),
                )
                .with_help(format!("to scope a test to it, write `... IN {region}`")));
            }
            return Ok(Expr::new(ExprKind::RegionPresent(region), t.span));
        }
        let err = QueryError::new(
            ErrorKind::UnknownName,
            t.span,
            format!("unknown attribute `{name}` at column {}", self.col(t.span)),
        );
        Err(match suggestion(name) {
            Some(help) => err.with_help(help),
            None => err,
        })
    }
}

fn region_list() -> String {
    let names: Vec<&str> = Region::ALL.iter().map(|r| r.name()).collect();
    format!("the regions are {}", names.join(", "))
}

/// The closest attribute or region to an unknown operand name.
fn suggestion(name: &str) -> Option<String> {
    use crate::labels::attribute::{edit_distance, normalize};
    let key = normalize(name);
    let attr = Attribute::nearest(name).map(|a| {
        let d = std::iter::once(a.name())
            .chain(a.aliases().iter().copied())
            .map(|c| edit_distance(&key, &normalize(c)))
            .min()
            .unwrap_or(usize::MAX);
        (a, d)
    });
    let region = Region::nearest_with_distance(name);
    match (attr, region) {
        (Some((_, da)), Some((r, dr))) if dr < da => Some(format!("did you mean the region `{r}`?")),
        (None, Some((r, _))) => Some(format!("did you mean the region `{r}`?")),
        (Some((a, _)), _) => Some(format!("did you mean `{}`?", a.name())),
        (None, None) => None,
    }
}
