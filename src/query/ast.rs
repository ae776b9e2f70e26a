//! The query syntax tree. Every node carries the byte span of the text it came from.

use std::fmt;

use crate::labels::Attribute;
use crate::labels::Region;

/// A half-open byte range `start..end` in the query text.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub struct Span {
    pub start: usize,
    pub end: usize,
}

impl Span {
    pub fn new(start: usize, end: usize) -> Span {
        Span { start, end }
    }

    /// The smallest span covering both.
    pub fn to(self, other: Span) -> Span {
        Span { start: self.start.min(other.start), end: self.end.max(other.end) }
    }
}

/// A comparison operator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CmpOp {
    Gt,
    Ge,
    Lt,
    Le,
}

impl CmpOp {
    pub fn symbol(self) -> &'static str {
        match self {
            CmpOp::Gt => ">",
            CmpOp::Ge => ">=",
            CmpOp::Lt => "<",
            CmpOp::Le => "<=",
        }
    }

    /// Whether `value` satisfies `value <op> threshold`.
    pub fn holds(self, value: f64, threshold: f64) -> bool {
        match self {
            CmpOp::Gt => value > threshold,
            CmpOp::Ge => value >= threshold,
            CmpOp::Lt => value < threshold,
            CmpOp::Le => value <= threshold,
        }
    }
}

/// `<op> value` after an attribute.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Comparison {
    pub op: CmpOp,
    pub value: f64,
    /// True when the semantic check filled in the default (bare attribute).
    pub implicit: bool,
}

/// A positive length of time, in whole milliseconds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Duration {
    pub millis: u64,
}

impl Duration {
    pub fn as_std(self) -> std::time::Duration {
        std::time::Duration::from_millis(self.millis)
    }

    pub fn as_secs_f64(self) -> f64 {
        self.millis as f64 / 1000.0
    }
}

impl fmt::Display for Duration {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.millis.is_multiple_of(1000) {
            write!(f, "{}s", self.millis / 1000)
        } else {
            write!(f, "{}ms", self.millis)
        }
    }
}

/// A region named after `IN`, with its span.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct RegionRef {
    pub region: Region,
    pub span: Span,
}

/// The sequence operators (`A THEN B`, `A BEFORE B`, `A AFTER B`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SeqOp {
    Then,
    Before,
    After,
}

impl SeqOp {
    pub fn keyword(self) -> &'static str {
        match self {
            SeqOp::Then => "THEN",
            SeqOp::Before => "BEFORE",
            SeqOp::After => "AFTER",
        }
    }
}

/// An expression node with its span.
#[derive(Clone, Debug, PartialEq)]
pub struct Expr {
    pub kind: ExprKind,
    pub span: Span,
}

#[derive(Clone, Debug, PartialEq)]
pub enum ExprKind {
    /// An attribute test. `cmp` is `None` only before the semantic check, for a bare name.
    Attr {
        attr: Attribute,
        cmp: Option<Comparison>,
    },
    /// A bare region name: the region is present (non-empty) in the frame.
    RegionPresent(Region),
    Not(Box<Expr>),
    /// Per place: both hold at the same place (vehicle or intersection) of the frame.
    And(Box<Expr>, Box<Expr>),
    /// Per place: either holds at the place.
    Or(Box<Expr>, Box<Expr>),
    /// `lhs WHILE rhs`: both hold in the same frame, each at a place of its own.
    While(Box<Expr>, Box<Expr>),
    /// `expr IN region`.
    In(Box<Expr>, RegionRef),
    /// `expr FOR duration`: holds for at least that long.
    For(Box<Expr>, Duration),
    /// `lhs THEN|BEFORE|AFTER rhs [WITHIN duration]`.
    Seq {
        op: SeqOp,
        lhs: Box<Expr>,
        rhs: Box<Expr>,
        within: Option<Duration>,
    },
    /// `lhs DURING rhs`.
    During(Box<Expr>, Box<Expr>),
}

impl Expr {
    pub fn new(kind: ExprKind, span: Span) -> Expr {
        Expr { kind, span }
    }

    /// What the expression reads of the HD map, by name, in order of appearance: map tags
    /// (`four_way`) and map regions (`intersection`). A log without a map has none of them.
    pub fn map_needs(&self) -> Vec<String> {
        fn walk(e: &Expr, out: &mut Vec<String>) {
            let mut add = |s: String| {
                if !out.contains(&s) {
                    out.push(s);
                }
            };
            let is_map = |r: Region| matches!(r, Region::Intersection | Region::Crosswalk);
            match &e.kind {
                ExprKind::Attr { attr, .. } if attr.group() == crate::labels::AttributeGroup::Map => {
                    add(attr.name().to_string())
                }
                ExprKind::Attr { .. } => {}
                ExprKind::RegionPresent(r) if is_map(*r) => add(r.name().to_string()),
                ExprKind::RegionPresent(_) => {}
                ExprKind::In(inner, r) => {
                    if is_map(r.region) {
                        add(format!("IN {}", r.region.name()));
                    }
                    walk(inner, out);
                }
                ExprKind::Not(a) | ExprKind::For(a, _) => walk(a, out),
                ExprKind::And(a, b) | ExprKind::Or(a, b) | ExprKind::While(a, b) | ExprKind::During(a, b) => {
                    walk(a, out);
                    walk(b, out);
                }
                ExprKind::Seq { lhs, rhs, .. } => {
                    walk(lhs, out);
                    walk(rhs, out);
                }
            }
        }
        let mut out = Vec::new();
        walk(self, &mut out);
        out
    }

    /// Number of nodes in the tree.
    pub fn node_count(&self) -> usize {
        1 + match &self.kind {
            ExprKind::Attr { .. } | ExprKind::RegionPresent(_) => 0,
            ExprKind::Not(e) | ExprKind::In(e, _) | ExprKind::For(e, _) => e.node_count(),
            ExprKind::And(a, b) | ExprKind::Or(a, b) | ExprKind::While(a, b) | ExprKind::During(a, b) => {
                a.node_count() + b.node_count()
            }
            ExprKind::Seq { lhs, rhs, .. } => lhs.node_count() + rhs.node_count(),
        }
    }
}

/// The canonical, fully parenthesised form: every operator application is wrapped in
/// parentheses, keywords are upper case and names canonical.
impl fmt::Display for Expr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.kind {
            ExprKind::Attr { attr, cmp: None } => write!(f, "{attr}"),
            ExprKind::Attr { attr, cmp: Some(c) } => write!(f, "{attr} {} {}", c.op.symbol(), c.value),
            ExprKind::RegionPresent(r) => write!(f, "{r}"),
            ExprKind::Not(e) => write!(f, "(NOT {e})"),
            ExprKind::And(a, b) => write!(f, "({a} AND {b})"),
            ExprKind::Or(a, b) => write!(f, "({a} OR {b})"),
            ExprKind::In(e, r) => write!(f, "({e} IN {})", r.region),
            ExprKind::For(e, d) => write!(f, "({e} FOR {d})"),
            ExprKind::Seq { op, lhs, rhs, within: None } => write!(f, "({lhs} {} {rhs})", op.keyword()),
            ExprKind::Seq { op, lhs, rhs, within: Some(d) } => {
                write!(f, "({lhs} {} {rhs} WITHIN {d})", op.keyword())
            }
            ExprKind::During(a, b) => write!(f, "({a} DURING {b})"),
            ExprKind::While(a, b) => write!(f, "({a} WHILE {b})"),
        }
    }
}
