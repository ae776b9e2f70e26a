//! Compiling a checked [`Query`] into a [`Plan`]: every attribute test resolved to the
//! stored columns it reads (attribute x region, see [`crate::pool::Column`]), durations in
//! milliseconds, and the [`Support`] that tells the index which logs can match at all.
//! Pure; the meaning of each node is in `GRAMMAR.md` (Semantics).

use std::fmt;

use super::{CmpOp, Expr, ExprKind, Query, Region, SeqOp};
use crate::labels::{Attribute, AttributeKind};
use crate::pool::{Column, MAP_REGIONS};

/// An executable query.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// The canonical form of the query.
    pub query: String,
    pub root: Node,
    /// The distinct columns the plan reads; leaves refer to them by position.
    pub columns: Vec<Column>,
}

/// What a node computes per frame, as a score in `[0, 1]`.
#[derive(Clone, Debug, PartialEq)]
pub enum Node {
    /// An attribute test on the minimum of its columns (one per region in scope).
    Test {
        label: String,
        attr: Attribute,
        op: CmpOp,
        threshold: f64,
        columns: Vec<usize>,
    },
    /// A region is present: the minimum of its presence columns; 1 when it reads none
    /// (`front`, `behind`, `around` and `full` are always there).
    Present {
        label: String,
        columns: Vec<usize>,
    },
    Not(Box<Node>),
    And(Box<Node>, Box<Node>),
    Or(Box<Node>, Box<Node>),
    For(Box<Node>, u64),
    Seq {
        op: SeqOp,
        lhs: Box<Node>,
        rhs: Box<Node>,
        within_ms: Option<u64>,
    },
    During(Box<Node>, Box<Node>),
}

/// Where the root can score above 0, as far as the index's terms can tell. A `Term`
/// matches the frames whose stored value of the column is above 0.
#[derive(Clone, Debug, PartialEq)]
pub enum Support {
    /// Any frame of any log.
    All,
    Term(Column),
    /// Frames matching every part.
    And(Vec<Support>),
    /// Frames matching some part.
    Or(Vec<Support>),
    /// Logs that have frames matching every part (not necessarily the same frames).
    LogsAnd(Vec<Support>),
    /// Logs that have frames matching some part.
    LogsOr(Vec<Support>),
}

impl Support {
    /// True when the support says something about single frames (not only logs).
    pub fn is_frame_level(&self) -> bool {
        match self {
            Support::All | Support::Term(_) => true,
            Support::And(v) | Support::Or(v) => v.iter().all(Support::is_frame_level),
            Support::LogsAnd(_) | Support::LogsOr(_) => false,
        }
    }

    fn and(parts: Vec<Support>) -> Support {
        let mut parts: Vec<Support> = parts.into_iter().filter(|p| *p != Support::All).collect();
        match parts.len() {
            0 => Support::All,
            1 => parts.pop().expect("one"),
            _ if parts.iter().all(Support::is_frame_level) => Support::And(parts),
            _ => Support::LogsAnd(parts),
        }
    }

    fn logs_and(parts: Vec<Support>) -> Support {
        let mut parts: Vec<Support> = parts.into_iter().filter(|p| *p != Support::All).collect();
        match parts.len() {
            0 => Support::All,
            1 => parts.pop().expect("one"),
            _ => Support::LogsAnd(parts),
        }
    }

    fn or(parts: Vec<Support>) -> Support {
        if parts.contains(&Support::All) {
            Support::All
        } else if parts.iter().all(Support::is_frame_level) {
            Support::Or(parts)
        } else {
            Support::LogsOr(parts)
        }
    }
}

impl fmt::Display for Support {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let list = |f: &mut fmt::Formatter<'_>, name: &str, v: &[Support]| {
            write!(f, "{name}(")?;
            for (i, s) in v.iter().enumerate() {
                if i > 0 {
                    write!(f, ", ")?;
                }
                write!(f, "{s}")?;
            }
            write!(f, ")")
        };
        match self {
            Support::All => write!(f, "all frames"),
            Support::Term(c) => write!(f, "{}", column_name(*c)),
            Support::And(v) => list(f, "and", v),
            Support::Or(v) => list(f, "or", v),
            Support::LogsAnd(v) => list(f, "logs-and", v),
            Support::LogsOr(v) => list(f, "logs-or", v),
        }
    }
}

/// A readable name of a column: `braking@front`, `intersection@front?`.
pub fn column_name(c: Column) -> String {
    match c {
        Column::Score(a, r) => format!("{a}@{r}"),
        Column::Presence(m, r) => format!("{m}@{r}?"),
    }
}

impl Plan {
    /// Compiles a checked query.
    pub fn compile(query: &Query) -> Plan {
        let mut columns = Vec::new();
        let root = compile(&query.expr, &[], &mut columns);
        Plan { query: query.to_string(), root, columns }
    }

    /// Where the root can be above 0.
    pub fn support(&self) -> Support {
        support(&self.root, &self.columns)
    }

    /// The attributes the plan reads.
    pub fn attributes(&self) -> Vec<Attribute> {
        let mut out: Vec<Attribute> = self
            .columns
            .iter()
            .filter_map(|c| match c {
                Column::Score(a, _) => Some(*a),
                Column::Presence(..) => None,
            })
            .collect();
        out.sort();
        out.dedup();
        out
    }
}

fn intern(columns: &mut Vec<Column>, c: Column) -> usize {
    match columns.iter().position(|&x| x == c) {
        Some(i) => i,
        None => {
            columns.push(c);
            columns.len() - 1
        }
    }
}

/// The regions in scope, without `full` and duplicates; empty means `full`.
fn push_scope(scope: &[Region], region: Region) -> Vec<Region> {
    let mut out = scope.to_vec();
    if region != Region::Full && !out.contains(&region) {
        out.push(region);
    }
    out
}

fn compile(expr: &Expr, scope: &[Region], columns: &mut Vec<Column>) -> Node {
    let b = |e: &Expr, columns: &mut Vec<Column>| Box::new(compile(e, scope, columns));
    match &expr.kind {
        ExprKind::Attr { attr, cmp } => {
            let cmp = cmp.expect("a checked query has every comparison");
            let regions = if scope.is_empty() { vec![Region::Full] } else { scope.to_vec() };
            let cols = regions.iter().map(|&r| intern(columns, Column::Score(*attr, r))).collect();
            let mut label = format!("{attr} {} {}", cmp.op.symbol(), cmp.value);
            if !scope.is_empty() {
                // Innermost scope first, as the query reads: `x IN crosswalk IN front`.
                let names: Vec<&str> = scope.iter().rev().map(|r| r.name()).collect();
                label = format!("{label} IN {}", names.join(" IN "));
            }
            Node::Test { label, attr: *attr, op: cmp.op, threshold: cmp.value, columns: cols }
        }
        ExprKind::RegionPresent(region) => {
            let mut all = vec![*region];
            for &r in scope {
                if !all.contains(&r) {
                    all.push(r);
                }
            }
            let mut cols = Vec::new();
            for &m in all.iter().filter(|r| MAP_REGIONS.contains(r)) {
                for &s in &all {
                    cols.push(intern(columns, Column::Presence(m, s)));
                }
            }
            cols.dedup();
            let names: Vec<&str> = all.iter().map(|r| r.name()).collect();
            Node::Present { label: names.join(" IN "), columns: cols }
        }
        ExprKind::Not(e) => Node::Not(b(e, columns)),
        ExprKind::And(x, y) => Node::And(b(x, columns), b(y, columns)),
        ExprKind::Or(x, y) => Node::Or(b(x, columns), b(y, columns)),
        ExprKind::In(e, r) => compile(e, &push_scope(scope, r.region), columns),
        ExprKind::For(e, d) => Node::For(b(e, columns), d.millis),
        ExprKind::Seq { op, lhs, rhs, within } => Node::Seq {
            op: *op,
            lhs: b(lhs, columns),
            rhs: b(rhs, columns),
            within_ms: within.map(|d| d.millis),
        },
        ExprKind::During(x, y) => Node::During(b(x, columns), b(y, columns)),
    }
}

/// Differences smaller than this are ignored by comparisons, so that an actor pooled to
/// 0.99999994 counts as one (the index's quantization snaps to the same tolerance).
pub const COMPARISON_TOLERANCE: f64 = 1e-6;

/// `v <op> threshold`, ignoring differences below [`COMPARISON_TOLERANCE`].
pub fn compare(op: CmpOp, v: f64, threshold: f64) -> bool {
    let t = COMPARISON_TOLERANCE;
    match op {
        CmpOp::Gt => v > threshold + t,
        CmpOp::Ge => v >= threshold - t,
        CmpOp::Lt => v < threshold - t,
        CmpOp::Le => v <= threshold + t,
    }
}

/// Whether a test can pass on a value of 0 (then any frame may match).
fn passes_at_zero(op: CmpOp, threshold: f64) -> bool {
    compare(op, 0.0, threshold)
}

fn support(node: &Node, columns: &[Column]) -> Support {
    match node {
        Node::Test { op, threshold, columns: cols, .. } => {
            if passes_at_zero(*op, *threshold) {
                Support::All
            } else {
                Support::and(cols.iter().map(|&c| Support::Term(columns[c])).collect())
            }
        }
        Node::Present { columns: cols, .. } => {
            Support::and(cols.iter().map(|&c| Support::Term(columns[c])).collect())
        }
        Node::Not(_) => Support::All,
        Node::And(a, b) => Support::and(vec![support(a, columns), support(b, columns)]),
        Node::Or(a, b) => Support::or(vec![support(a, columns), support(b, columns)]),
        Node::For(a, _) => support(a, columns),
        Node::Seq { op: SeqOp::Then, lhs, rhs, .. } | Node::During(lhs, rhs) => {
            Support::logs_and(vec![support(lhs, columns), support(rhs, columns)])
        }
        Node::Seq { lhs, rhs, .. } => Support::logs_and(vec![support(lhs, columns), support(rhs, columns)]),
    }
}

/// The score of one test on the value `v`: for a discrete (probability) attribute, the
/// probability of the tested side (`p` for `>`/`>=`, `1 - p` for `<`/`<=`) when the test
/// passes; for densities and speed, 1 when it passes; 0 when it fails.
pub fn test_score(attr: Attribute, op: CmpOp, threshold: f64, v: f32) -> f32 {
    if !compare(op, f64::from(v), threshold) {
        return 0.0;
    }
    match (attr.kind(), op) {
        (AttributeKind::Discrete, CmpOp::Gt | CmpOp::Ge) => v.clamp(0.0, 1.0),
        (AttributeKind::Discrete, CmpOp::Lt | CmpOp::Le) => (1.0 - v).clamp(0.0, 1.0),
        _ => 1.0,
    }
}

impl Node {
    /// A one-line description of the node (the leaves' labels, the operators' names).
    pub fn describe(&self) -> String {
        match self {
            Node::Test { label, .. } => label.clone(),
            Node::Present { label, .. } => format!("{label} (present)"),
            Node::Not(_) => "NOT: 1 - a".to_string(),
            Node::And(..) => "AND: a * b".to_string(),
            Node::Or(..) => "OR: a + b - a*b".to_string(),
            Node::For(_, ms) => format!("FOR {ms} ms"),
            Node::Seq { op, within_ms, .. } => match within_ms {
                Some(ms) => format!("{} WITHIN {ms} ms", op.keyword()),
                None => op.keyword().to_string(),
            },
            Node::During(..) => "DURING".to_string(),
        }
    }

    /// The node's children, in order.
    pub fn children(&self) -> Vec<&Node> {
        match self {
            Node::Test { .. } | Node::Present { .. } => vec![],
            Node::Not(a) | Node::For(a, _) => vec![a],
            Node::And(a, b) | Node::Or(a, b) | Node::During(a, b) => vec![a, b],
            Node::Seq { lhs, rhs, .. } => vec![lhs, rhs],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::query::parse;

    fn plan(q: &str) -> Plan {
        Plan::compile(&parse(q).unwrap())
    }

    #[test]
    fn leaves_read_one_column_per_scope() {
        let p = plan("braking_for AND 4-way IN front");
        assert_eq!(
            p.columns,
            vec![
                Column::Score(Attribute::BrakingFor, Region::Full),
                Column::Score(Attribute::FourWay, Region::Front)
            ]
        );
        let p = plan("(braking IN front) IN intersection");
        assert_eq!(
            p.columns,
            vec![
                Column::Score(Attribute::Braking, Region::Intersection),
                Column::Score(Attribute::Braking, Region::Front)
            ]
        );
    }

    #[test]
    fn support_is_tight_for_positive_tests_and_all_under_not() {
        let p = plan("braking_for AND 4-way IN front");
        assert_eq!(
            p.support(),
            Support::And(vec![
                Support::Term(Column::Score(Attribute::BrakingFor, Region::Full)),
                Support::Term(Column::Score(Attribute::FourWay, Region::Front))
            ])
        );
        assert_eq!(plan("NOT braking").support(), Support::All);
        assert_eq!(plan("pedestrian_density < 1").support(), Support::All);
        assert_eq!(plan("braking OR NOT stopped").support(), Support::All);
        assert!(!plan("braking THEN stopped WITHIN 5s").support().is_frame_level());
        // Only fixed regions: always present.
        assert_eq!(plan("front").support(), Support::All);
        assert_eq!(
            plan("crosswalk IN front").support(),
            Support::And(vec![
                Support::Term(Column::Presence(Region::Crosswalk, Region::Crosswalk)),
                Support::Term(Column::Presence(Region::Crosswalk, Region::Front))
            ])
        );
    }

    #[test]
    fn test_scores_follow_the_tested_side() {
        assert_eq!(test_score(Attribute::Braking, CmpOp::Gt, 0.5, 0.8), 0.8);
        assert_eq!(test_score(Attribute::Braking, CmpOp::Gt, 0.5, 0.4), 0.0);
        assert!((test_score(Attribute::Braking, CmpOp::Lt, 0.2, 0.1) - 0.9).abs() < 1e-6);
        assert_eq!(test_score(Attribute::VehicleDensity, CmpOp::Ge, 5.0, 7.5), 1.0);
        assert_eq!(test_score(Attribute::Speed, CmpOp::Gt, 10.0, 9.0), 0.0);
    }
}
