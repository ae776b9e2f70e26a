//! Compiling a checked [`Query`] into a [`Plan`]: every attribute test resolved to the
//! stored columns it reads (attribute x region, see [`crate::pool::Column`]), durations in
//! milliseconds, and the [`Support`] that tells the index which logs can match at all.
//! Pure; the meaning of each node is in `GRAMMAR.md` (Semantics).

use std::fmt;

use super::{CmpOp, Expr, ExprKind, Query, SeqOp};
use crate::labels::Region;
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
    /// The distinct attributes the plan reads at places; [`PlaceExpr::Test`] refers to
    /// them by position.
    pub place_attributes: Vec<Attribute>,
    /// What the query reads of the HD map ([`crate::query::Expr::map_needs`]): logs without
    /// a map are left out of its search.
    pub map_needs: Vec<String>,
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
    /// A composition evaluated at every place of the frame ([`crate::places`]), pooled by
    /// the maximum over the places: `GRAMMAR.md`, "Places".
    Places(Box<PlacesNode>),
}

/// A per-place composition and what bounds it from the pooled columns.
#[derive(Clone, Debug, PartialEq)]
pub struct PlacesNode {
    pub label: String,
    pub expr: PlaceExpr,
    /// The frame-level values the composition multiplies by (densities and other
    /// whole-frame operands of its `AND`s); [`PlaceExpr::Frame`] refers to them.
    pub factors: Vec<Node>,
    /// An upper bound of the pooled value from the pooled columns (the maximum over
    /// places of a product is at most the product of the maxima); None: no bound (1).
    pub bound: Option<Box<Node>>,
    /// True when only the frames whose bound reaches the minimum score need the exact
    /// value: every operator above the node keeps frames below the minimum score below
    /// it (`AND`, `FOR` and the temporal operators; not `NOT` or `OR`).
    pub cut_at_min_score: bool,
    /// The bound is the exact frame value (one `>` test alone: its pooled column is the
    /// maximum over the places), so no place is read to score; places are still read to
    /// say where a hit is.
    pub bound_is_exact: bool,
    /// For `x AND NOT y AND ...` with one `>` test `x` (and frame factors): bounds of the
    /// negated operands. On a frame where every one is 0, no place has any of them, every
    /// negation is 1 and the bound is the exact value: no place is read.
    pub absent: Vec<Node>,
}

/// A composition at one place.
#[derive(Clone, Debug, PartialEq)]
pub enum PlaceExpr {
    /// An attribute's value at the place, tested; 0 unless the place lies in every region
    /// of `regions` (bits of [`crate::places::region_bit`]) and, for a vehicle tag, is a
    /// vehicle.
    Test {
        attr: Attribute,
        /// Position in [`Plan::place_attributes`].
        slot: usize,
        op: CmpOp,
        threshold: f64,
        regions: u8,
    },
    /// 1 when the place lies in every region of `regions`.
    Region(u8),
    Not(Box<PlaceExpr>),
    And(Box<PlaceExpr>, Box<PlaceExpr>),
    Or(Box<PlaceExpr>, Box<PlaceExpr>),
    /// A frame-level value ([`PlacesNode::factors`]), the same at every place.
    Frame(usize),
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
        Plan::compile_with(query, false)
    }

    /// Compiles a query with the semantics sdvsearch had before composition per place:
    /// every operand pooled over its region first, then combined (and a bare region in an
    /// `AND` scoping the other operands). For `eval-queries`' count of the hits that reading
    /// gets wrong; not for searching.
    pub fn compile_pooled(query: &Query) -> Plan {
        Plan::compile_with(query, true)
    }

    fn compile_with(query: &Query, pooled: bool) -> Plan {
        let mut c = Compiler { columns: Vec::new(), place_attributes: Vec::new(), pooled };
        let compiled = c.compile(&query.expr, &[]);
        let mut root = c.pooled_frame(compiled);
        mark_cuts(&mut root, true);
        prune_columns(&mut root, &mut c.columns);
        Plan {
            query: query.to_string(),
            root,
            columns: c.columns,
            place_attributes: c.place_attributes,
            map_needs: query.expr.map_needs(),
        }
    }

    /// Where the root can be above 0.
    pub fn support(&self) -> Support {
        support(&self.root, &self.columns)
    }

    /// Whether the plan has a `THEN` (whose spans cover frames where neither side holds).
    pub fn has_then(&self) -> bool {
        fn walk(n: &Node) -> bool {
            matches!(n, Node::Seq { op: SeqOp::Then, .. }) || n.children().into_iter().any(walk)
        }
        walk(&self.root)
    }

    /// For a plan with temporal operators: the frames outside which every operand is 0, as
    /// one frame-level support (the union of the operands' supports), when evaluating only
    /// those frames tells exactly which logs have a hit. That holds when no operand can be
    /// above 0 outside its terms (no `NOT`, no test that passes at 0, no fixed region) and
    /// no temporal operator reads another's output (`THEN`'s value fills the gap between
    /// its episodes, which the frames of the operands do not have). None otherwise.
    pub fn sparse_frames(&self) -> Option<Support> {
        fn temporal(n: &Node) -> bool {
            matches!(n, Node::For(..) | Node::Seq { .. } | Node::During(..))
        }
        fn leaves(n: &Node, columns: &[Column], under_temporal: bool, out: &mut Vec<Support>) -> bool {
            match n {
                Node::Not(_) => false,
                Node::Test { .. } | Node::Present { .. } => {
                    let s = support(n, columns);
                    if s == Support::All {
                        return false;
                    }
                    out.push(s);
                    true
                }
                Node::Places(p) => match &p.bound {
                    Some(b) if p.factors.is_empty() => {
                        let s = support(b, columns);
                        if s == Support::All || !s.is_frame_level() {
                            return false;
                        }
                        out.push(s);
                        true
                    }
                    _ => false,
                },
                other => {
                    let t = temporal(other);
                    if t && under_temporal {
                        return false;
                    }
                    other.children().into_iter().all(|c| leaves(c, columns, under_temporal || t, out))
                }
            }
        }
        if !temporal(&self.root) && !self.root.children().iter().any(|c| temporal(c)) {
            return None;
        }
        let mut parts = Vec::new();
        if !leaves(&self.root, &self.columns, false, &mut parts) {
            return None;
        }
        Some(Support::or(parts))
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
        out.extend(self.place_attributes.iter().copied());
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

/// A compiled subexpression: a value per frame, or a composition per place.
enum Compiled {
    Frame(Node),
    /// Per place. `anchored`: true when some test or region holds at the place (not only
    /// negations), so that the composition says something about that place; `regions_only`:
    /// only region operands, which the frame-level presence columns answer.
    Spatial {
        expr: PlaceExpr,
        factors: Vec<Node>,
        bound: Option<Node>,
        label: String,
        regions_only: bool,
    },
    /// `NOT x` of a per-place `x`: per place when composed with an anchored operand, else
    /// `1 - x` pooled (no place satisfies `x`).
    Negated(Box<Compiled>),
}

struct Compiler {
    columns: Vec<Column>,
    place_attributes: Vec<Attribute>,
    /// Pool every operand first ([`Plan::compile_pooled`]).
    pooled: bool,
}

/// The conjuncts of a per-place `AND` chain, however parenthesised.
fn place_conjuncts(e: &PlaceExpr) -> Vec<&PlaceExpr> {
    fn walk<'a>(e: &'a PlaceExpr, out: &mut Vec<&'a PlaceExpr>) {
        match e {
            PlaceExpr::And(x, y) => {
                walk(x, out);
                walk(y, out);
            }
            other => out.push(other),
        }
    }
    let mut out = Vec::new();
    walk(e, &mut out);
    out
}

/// The operands of an `AND` chain, however parenthesised.
fn conjuncts<'a>(e: &'a Expr, out: &mut Vec<&'a Expr>) {
    match &e.kind {
        ExprKind::And(a, b) => {
            conjuncts(a, out);
            conjuncts(b, out);
        }
        _ => out.push(e),
    }
}

/// The product of two optional bounds (None: 1).
fn and_bound(a: Option<Node>, b: Option<Node>) -> Option<Node> {
    match (a, b) {
        (Some(a), Some(b)) => Some(Node::And(Box::new(a), Box::new(b))),
        (a, None) => a,
        (None, b) => b,
    }
}

/// Shifts a composition's references to frame factors by `by` (when its factors are
/// appended after another's).
fn shift_frames(e: PlaceExpr, by: usize) -> PlaceExpr {
    match e {
        PlaceExpr::Frame(i) => PlaceExpr::Frame(i + by),
        PlaceExpr::Not(x) => PlaceExpr::Not(Box::new(shift_frames(*x, by))),
        PlaceExpr::And(x, y) => {
            PlaceExpr::And(Box::new(shift_frames(*x, by)), Box::new(shift_frames(*y, by)))
        }
        PlaceExpr::Or(x, y) => PlaceExpr::Or(Box::new(shift_frames(*x, by)), Box::new(shift_frames(*y, by))),
        other => other,
    }
}

impl Compiler {
    fn col(&mut self, c: Column) -> usize {
        intern(&mut self.columns, c)
    }

    fn place_slot(&mut self, a: Attribute) -> usize {
        match self.place_attributes.iter().position(|&x| x == a) {
            Some(i) => i,
            None => {
                self.place_attributes.push(a);
                self.place_attributes.len() - 1
            }
        }
    }

    /// A subexpression as a per-place composition: its expression, frame factors, bound
    /// and label.
    fn as_place(&mut self, c: Compiled) -> (PlaceExpr, Vec<Node>, Option<Node>, String) {
        match c {
            Compiled::Spatial { expr, factors, bound, label, .. } => (expr, factors, bound, label),
            Compiled::Negated(x) => {
                let (e, f, _, label) = self.as_place(*x);
                (PlaceExpr::Not(Box::new(e)), f, None, format!("NOT {label}"))
            }
            Compiled::Frame(n) => {
                let label = n.describe();
                (PlaceExpr::Frame(0), vec![n.clone()], Some(n), label)
            }
        }
    }

    fn is_anchored(c: &Compiled) -> bool {
        matches!(c, Compiled::Spatial { .. })
    }

    /// Two compositions joined per place by `op`.
    fn join(&mut self, a: Compiled, b: Compiled, and: bool) -> Compiled {
        let regions_only = matches!(a, Compiled::Spatial { regions_only: true, .. })
            && matches!(b, Compiled::Spatial { regions_only: true, .. });
        let (ea, mut fa, ba, la) = self.as_place(a);
        let (eb, fb, bb, lb) = self.as_place(b);
        let eb = shift_frames(eb, fa.len());
        fa.extend(fb);
        let (expr, bound, label) = if and {
            (PlaceExpr::And(Box::new(ea), Box::new(eb)), and_bound(ba, bb), format!("({la} AND {lb})"))
        } else {
            let bound = match (ba, bb) {
                (Some(x), Some(y)) => Some(Node::Or(Box::new(x), Box::new(y))),
                _ => None,
            };
            (PlaceExpr::Or(Box::new(ea), Box::new(eb)), bound, format!("({la} OR {lb})"))
        };
        Compiled::Spatial { expr, factors: fa, bound, label, regions_only }
    }

    /// A test on the pooled columns of `attr` over every region of `regions` (bits; none:
    /// `full`), the minimum of them.
    fn column_test(&mut self, attr: Attribute, op: CmpOp, threshold: f64, regions: u8) -> Node {
        let mut scope: Vec<Region> =
            Region::ALL.iter().copied().filter(|&r| regions & crate::places::region_bit(r) != 0).collect();
        if scope.is_empty() {
            scope.push(Region::Full);
        }
        let columns = scope.iter().map(|&r| self.col(Column::Score(attr, r))).collect();
        Node::Test { label: format!("{attr} {} {threshold}", op.symbol()), attr, op, threshold, columns }
    }

    /// An upper bound, from the pooled columns, of a composition's value at any place.
    fn place_bound(&mut self, e: &PlaceExpr) -> Option<Node> {
        match e {
            PlaceExpr::Test { attr, op, threshold, regions, .. } => {
                if passes_at_zero(*op, *threshold) {
                    return None;
                }
                let mut scope: Vec<Region> = Region::ALL
                    .iter()
                    .copied()
                    .filter(|&r| regions & crate::places::region_bit(r) != 0)
                    .collect();
                if scope.is_empty() {
                    scope.push(Region::Full);
                }
                let columns = scope.iter().map(|&r| self.col(Column::Score(*attr, r))).collect();
                Some(Node::Test {
                    label: format!("{attr}"),
                    attr: *attr,
                    op: *op,
                    threshold: *threshold,
                    columns,
                })
            }
            PlaceExpr::And(x, y) => {
                let (a, b) = (self.place_bound(x), self.place_bound(y));
                and_bound(a, b)
            }
            PlaceExpr::Or(x, y) => match (self.place_bound(x), self.place_bound(y)) {
                (Some(a), Some(b)) => Some(Node::Or(Box::new(a), Box::new(b))),
                _ => None,
            },
            PlaceExpr::Region(_) | PlaceExpr::Not(_) | PlaceExpr::Frame(_) => None,
        }
    }

    /// The bound of an `AND` chain of per-place conjuncts, each vehicle test on the columns
    /// of every region the chain asks the place to lie in (None when no conjunct bounds it).
    fn chain_bound(&mut self, e: &PlaceExpr, factors: &[Node]) -> Option<Node> {
        let parts = place_conjuncts(e);
        let required = parts.iter().fold(0u8, |b, p| match p {
            PlaceExpr::Test { regions, .. } | PlaceExpr::Region(regions) => b | regions,
            _ => b,
        });
        let mut bound = None;
        for p in parts {
            let b = match p {
                PlaceExpr::Test { attr, op, threshold, .. } if !passes_at_zero(*op, *threshold) => {
                    let bits = if crate::places::is_map_tag(*attr) { 0 } else { required };
                    Some(self.column_test(*attr, *op, *threshold, bits))
                }
                PlaceExpr::Frame(k) => factors.get(*k).cloned(),
                PlaceExpr::Or(..) => self.place_bound(p),
                // A place in a map region: that region is in view.
                PlaceExpr::Region(bits) => {
                    let columns: Vec<usize> = MAP_REGIONS
                        .iter()
                        .filter(|&&m| bits & crate::places::region_bit(m) != 0)
                        .map(|&m| self.col(Column::Presence(m, Region::Full)))
                        .collect();
                    (!columns.is_empty()).then(|| Node::Present { label: "in view".into(), columns })
                }
                _ => None,
            };
            bound = and_bound(bound, b);
        }
        bound
    }

    /// [`PlacesNode::absent`]: the bounds of the negated conjuncts of `x AND NOT y AND ...`
    /// when its other conjuncts are one test and frame factors; empty otherwise.
    fn absent_bounds(&mut self, e: &PlaceExpr) -> Vec<Node> {
        let parts = place_conjuncts(e);
        let tests = parts.iter().filter(|p| matches!(p, PlaceExpr::Test { .. })).count();
        let others = parts
            .iter()
            .filter(|p| !matches!(p, PlaceExpr::Test { .. } | PlaceExpr::Not(_) | PlaceExpr::Frame(_)))
            .count();
        if tests != 1 || others != 0 {
            return Vec::new();
        }
        let mut out = Vec::new();
        for p in parts {
            if let PlaceExpr::Not(inner) = p {
                match self.place_bound(inner) {
                    Some(b) => out.push(b),
                    None => return Vec::new(),
                }
            }
        }
        out
    }

    /// A frame-level value: a per-place composition pooled over the frame's places.
    fn pooled_frame(&mut self, c: Compiled) -> Node {
        match c {
            Compiled::Frame(n) => n,
            Compiled::Negated(x) => Node::Not(Box::new(self.pooled_frame(*x))),
            // Regions alone: the presence columns (the `front` region always has cells, even
            // where it has no place).
            Compiled::Spatial { regions_only: true, bound, .. } => {
                bound.unwrap_or(Node::Present { label: "full".into(), columns: vec![] })
            }
            Compiled::Spatial { expr, factors, mut bound, label, .. } => {
                // One `>` test alone: its pooled column over its scope is its frame value
                // (vehicle tags pool over the vehicles touching the region, map tags over its
                // cells: per cell, as the paper pools).
                let bound_is_exact = matches!(expr, PlaceExpr::Test { .. }) && bound.is_some();
                if let (true, PlaceExpr::Test { attr, op, threshold, regions, .. }) = (bound_is_exact, &expr)
                {
                    let mut test = self.column_test(*attr, *op, *threshold, *regions);
                    if let Node::Test { label: l, .. } = &mut test {
                        l.clone_from(&label);
                    }
                    bound = Some(test);
                }
                if !bound_is_exact {
                    // The place must lie in every region any conjunct asks for: tighter
                    // bounds (and candidate terms) for the vehicle tests.
                    bound = self.chain_bound(&expr, &factors).or(bound);
                }
                let absent = if bound.is_some() { self.absent_bounds(&expr) } else { Vec::new() };
                Node::Places(Box::new(PlacesNode {
                    label: if bound_is_exact { label } else { format!("{label} at one place") },
                    expr,
                    factors,
                    bound: bound.map(Box::new),
                    cut_at_min_score: false,
                    bound_is_exact,
                    absent,
                }))
            }
        }
    }

    fn frame(&mut self, e: &Expr, scope: &[Region]) -> Box<Node> {
        let c = self.compile(e, scope);
        Box::new(self.pooled_frame(c))
    }

    fn compile(&mut self, expr: &Expr, scope: &[Region]) -> Compiled {
        match &expr.kind {
            ExprKind::Attr { attr, cmp } => {
                let cmp = cmp.expect("a checked query has every comparison");
                let regions = if scope.is_empty() { vec![Region::Full] } else { scope.to_vec() };
                let map_place = crate::places::is_map_tag(*attr) && !self.pooled;
                // A map tag composed per place reads its columns over `full` (below).
                let cols = if map_place {
                    Vec::new()
                } else {
                    regions.iter().map(|&r| self.col(Column::Score(*attr, r))).collect()
                };
                let mut label = format!("{attr} {} {}", cmp.op.symbol(), cmp.value);
                if !scope.is_empty() {
                    // Innermost scope first, as the query reads: `x IN crosswalk IN front`.
                    let names: Vec<&str> = scope.iter().rev().map(|r| r.name()).collect();
                    label = format!("{label} IN {}", names.join(" IN "));
                }
                let test = Node::Test {
                    label: label.clone(),
                    attr: *attr,
                    op: cmp.op,
                    threshold: cmp.value,
                    columns: cols,
                };
                if !crate::places::is_spatial(*attr) || self.pooled {
                    return Compiled::Frame(test);
                }
                let slot = self.place_slot(*attr);
                let bits = scope.iter().fold(0u8, |b, &r| b | crate::places::region_bit(r));
                // The pooled maximum bounds a `>` test (for a map tag, over `full`: a place
                // may reach beyond the region's cells); nothing pooled bounds a `<` test.
                let bound = if passes_at_zero(cmp.op, cmp.value) {
                    None
                } else if crate::places::is_map_tag(*attr) {
                    Some(self.column_test(*attr, cmp.op, cmp.value, 0))
                } else {
                    Some(test)
                };
                Compiled::Spatial {
                    expr: PlaceExpr::Test {
                        attr: *attr,
                        slot,
                        op: cmp.op,
                        threshold: cmp.value,
                        regions: bits,
                    },
                    factors: vec![],
                    bound,
                    label,
                    regions_only: false,
                }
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
                        cols.push(self.col(Column::Presence(m, s)));
                    }
                }
                cols.dedup();
                let names: Vec<&str> = all.iter().map(|r| r.name()).collect();
                let label = names.join(" IN ");
                let bits = all.iter().fold(0u8, |b, &r| b | crate::places::region_bit(r));
                if self.pooled {
                    return Compiled::Frame(Node::Present { label, columns: cols });
                }
                Compiled::Spatial {
                    expr: PlaceExpr::Region(bits),
                    factors: vec![],
                    bound: Some(Node::Present { label: label.clone(), columns: cols }),
                    label,
                    regions_only: true,
                }
            }
            ExprKind::Not(e) => match self.compile(e, scope) {
                Compiled::Frame(n) => Compiled::Frame(Node::Not(Box::new(n))),
                Compiled::Negated(x) => *x,
                spatial => Compiled::Negated(Box::new(spatial)),
            },
            ExprKind::And(..) if self.pooled => {
                // The old rewrite: bare regions among the conjuncts scope the others.
                let mut all = Vec::new();
                conjuncts(expr, &mut all);
                let (regions, others): (Vec<&Expr>, Vec<&Expr>) =
                    all.into_iter().partition(|e| matches!(e.kind, ExprKind::RegionPresent(_)));
                let mut scope = scope.to_vec();
                if !others.is_empty() {
                    for r in &regions {
                        if let ExprKind::RegionPresent(r) = r.kind {
                            scope = push_scope(&scope, r);
                        }
                    }
                }
                let parts: Vec<&Expr> = if others.is_empty() { regions } else { others };
                let mut nodes =
                    parts.into_iter().map(|e| self.compile(e, &scope)).collect::<Vec<_>>().into_iter();
                let first = nodes.next().expect("an AND has operands");
                let first = self.pooled_frame(first);
                let node = nodes.fold(first, |acc, n| {
                    let n = self.pooled_frame(n);
                    Node::And(Box::new(acc), Box::new(n))
                });
                Compiled::Frame(node)
            }
            ExprKind::And(x, y) => {
                let (a, b) = (self.compile(x, scope), self.compile(y, scope));
                match (a, b) {
                    (a, b) if Self::is_anchored(&a) || Self::is_anchored(&b) => self.join(a, b, true),
                    // NOT a AND NOT b = NOT (a OR b), per place.
                    (Compiled::Negated(x), Compiled::Negated(y)) => {
                        Compiled::Negated(Box::new(self.join(*x, *y, false)))
                    }
                    (a, b) => {
                        let (a, b) = (self.pooled_frame(a), self.pooled_frame(b));
                        Compiled::Frame(Node::And(Box::new(a), Box::new(b)))
                    }
                }
            }
            ExprKind::Or(x, y) => {
                let (a, b) = (self.compile(x, scope), self.compile(y, scope));
                let per_place = |c: &Compiled| !matches!(c, Compiled::Frame(_));
                if Self::is_anchored(&a) && Self::is_anchored(&b) {
                    self.join(a, b, false)
                } else if per_place(&a) && per_place(&b) {
                    // A negation in an OR of per-place operands: NOT a OR b = NOT (a AND NOT b),
                    // per place (so that De Morgan's laws hold).
                    let negate = |c: Compiled| match c {
                        Compiled::Negated(x) => *x,
                        other => Compiled::Negated(Box::new(other)),
                    };
                    let (a, b) = (negate(a), negate(b));
                    Compiled::Negated(Box::new(self.join(a, b, true)))
                } else {
                    let (a, b) = (self.pooled_frame(a), self.pooled_frame(b));
                    Compiled::Frame(Node::Or(Box::new(a), Box::new(b)))
                }
            }
            ExprKind::While(x, y) => Compiled::Frame(Node::And(self.frame(x, scope), self.frame(y, scope))),
            ExprKind::In(e, r) => self.compile(e, &push_scope(scope, r.region)),
            ExprKind::For(e, d) => Compiled::Frame(Node::For(self.frame(e, scope), d.millis)),
            ExprKind::Seq { op, lhs, rhs, within } => Compiled::Frame(Node::Seq {
                op: *op,
                lhs: self.frame(lhs, scope),
                rhs: self.frame(rhs, scope),
                within_ms: within.map(|d| d.millis),
            }),
            ExprKind::During(x, y) => {
                Compiled::Frame(Node::During(self.frame(x, scope), self.frame(y, scope)))
            }
        }
    }
}

/// Drops the columns no node reads (compiling interns some before it knows which bound it
/// keeps) and renumbers the nodes' references.
fn prune_columns(root: &mut Node, columns: &mut Vec<Column>) {
    fn visit(n: &mut Node, f: &mut dyn FnMut(&mut usize)) {
        match n {
            Node::Test { columns, .. } | Node::Present { columns, .. } => {
                columns.iter_mut().for_each(&mut *f)
            }
            Node::Places(p) => {
                if let Some(b) = &mut p.bound {
                    visit(b, f);
                }
                p.factors.iter_mut().for_each(|x| visit(x, f));
                p.absent.iter_mut().for_each(|x| visit(x, f));
            }
            Node::Not(a) | Node::For(a, _) => visit(a, f),
            Node::And(a, b) | Node::Or(a, b) | Node::During(a, b) => {
                visit(a, f);
                visit(b, f);
            }
            Node::Seq { lhs, rhs, .. } => {
                visit(lhs, f);
                visit(rhs, f);
            }
        }
    }
    let mut used = vec![false; columns.len()];
    visit(root, &mut |c| used[*c] = true);
    let mut map = vec![usize::MAX; columns.len()];
    let mut kept = Vec::new();
    for (i, c) in columns.iter().enumerate() {
        if used[i] {
            map[i] = kept.len();
            kept.push(*c);
        }
    }
    visit(root, &mut |c| *c = map[*c]);
    *columns = kept;
}

/// Marks the per-place nodes whose exact value is needed only where their bound reaches
/// the minimum score: those under `AND`, `FOR` and the temporal operators alone, which
/// keep a frame below the minimum score below it.
fn mark_cuts(node: &mut Node, safe: bool) {
    match node {
        Node::Places(p) => p.cut_at_min_score = safe,
        Node::And(a, b) | Node::During(a, b) => {
            mark_cuts(a, safe);
            mark_cuts(b, safe);
        }
        Node::Seq { lhs, rhs, .. } => {
            mark_cuts(lhs, safe);
            mark_cuts(rhs, safe);
        }
        Node::For(a, _) => mark_cuts(a, safe),
        Node::Not(a) => mark_cuts(a, false),
        Node::Or(a, b) => {
            mark_cuts(a, false);
            mark_cuts(b, false);
        }
        Node::Test { .. } | Node::Present { .. } => {}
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
        Node::Places(p) => match &p.bound {
            Some(b) => support(b, columns),
            None => Support::All,
        },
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
            Node::Places(p) => p.label.clone(),
        }
    }

    /// The node's children, in order.
    pub fn children(&self) -> Vec<&Node> {
        match self {
            Node::Test { .. } | Node::Present { .. } => vec![],
            Node::Not(a) | Node::For(a, _) => vec![a],
            Node::And(a, b) | Node::Or(a, b) | Node::During(a, b) => vec![a, b],
            Node::Seq { lhs, rhs, .. } => vec![lhs, rhs],
            Node::Places(p) => p.factors.iter().collect(),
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
        // Per place: the one place is in front, so braking_for is bounded by its column in
        // front; a map tag by its column in `full` (a place may reach beyond the cells).
        let p = plan("braking_for AND 4-way IN front");
        assert_eq!(
            p.columns,
            vec![
                Column::Score(Attribute::FourWay, Region::Full),
                Column::Score(Attribute::BrakingFor, Region::Front)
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
                Support::Term(Column::Score(Attribute::BrakingFor, Region::Front)),
                Support::Term(Column::Score(Attribute::FourWay, Region::Full))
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
    fn compositions_are_typed_per_place_or_per_frame() {
        let is_places = |q: &str| matches!(plan(q).root, Node::Places(_));
        // Per place: compositions of vehicle and map tags and regions.
        assert!(is_places("blocked_by AND 4-way IN front"));
        assert!(is_places("(stopped AND NOT parked) IN front"));
        assert!(is_places("braking_for AND intersection"));
        assert!(is_places("stopped AND vehicle_density >= 2"));
        // Per frame: WHILE, a NOT alone, densities, regions alone.
        assert!(matches!(plan("stopped WHILE braking").root, Node::And(..)));
        assert!(matches!(plan("NOT stopped IN front").root, Node::Not(_)));
        assert!(matches!(plan("vehicle_density >= 2 IN intersection").root, Node::Test { .. }));
        assert!(matches!(plan("crosswalk IN front").root, Node::Present { .. }));
        // `A AND NOT B` knows when B is absent everywhere; the pooled reading has no places.
        match plan("(stopped AND NOT parked) IN front").root {
            Node::Places(p) => assert_eq!(p.absent.len(), 1),
            other => panic!("{other:?}"),
        }
        // A map region in the AND: candidates only where it is in view.
        assert_eq!(
            plan("(vehicle_density < 5) AND intersection").support(),
            Support::Term(Column::Presence(Region::Intersection, Region::Full))
        );
        let pooled = Plan::compile_pooled(&parse("blocked_by AND 4-way IN front").unwrap());
        assert!(pooled.place_attributes.is_empty());
        assert!(matches!(pooled.root, Node::And(..)));
    }

    #[test]
    fn temporal_plans_on_positive_operands_run_on_their_frames_first() {
        let s = plan("braking IN front THEN stopped IN front WITHIN 5s").sparse_frames();
        assert_eq!(
            s,
            Some(Support::Or(vec![
                Support::Term(Column::Score(Attribute::Braking, Region::Front)),
                Support::Term(Column::Score(Attribute::Stopped, Region::Front)),
            ]))
        );
        assert!(plan("blocked_by IN front FOR 2s").sparse_frames().is_some());
        // Not: a negation (above 0 off its terms), a pointwise plan, THEN over THEN.
        assert_eq!(plan("NOT braking THEN stopped").sparse_frames(), None);
        assert_eq!(plan("braking AND stopped").sparse_frames(), None);
        assert_eq!(plan("(braking THEN stopped) THEN parked").sparse_frames(), None);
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
