//! Semantic check: fills in default thresholds, validates comparisons, and rewrites
//! region operands of `AND` into `IN` scoping.

use super::error::{column, ErrorKind, QueryError};
use super::{
    CmpOp, Comparison, Expr, ExprKind, Note, RegionRef, Span, DEFAULT_DENSITY_COUNT, DEFAULT_PROBABILITY,
};
use crate::labels::{Attribute, AttributeKind};

/// Checks and normalises `expr`; `src` is the query text (for columns in messages).
pub fn check(expr: Expr, src: &str, notes: &mut Vec<Note>) -> Result<Expr, QueryError> {
    let span = expr.span;
    let kind = match expr.kind {
        ExprKind::Attr { attr, cmp } => ExprKind::Attr { attr, cmp: Some(comparison(attr, cmp, span, src)?) },
        ExprKind::RegionPresent(r) => ExprKind::RegionPresent(r),
        ExprKind::Not(e) => ExprKind::Not(Box::new(check(*e, src, notes)?)),
        ExprKind::Or(a, b) => {
            ExprKind::Or(Box::new(check(*a, src, notes)?), Box::new(check(*b, src, notes)?))
        }
        ExprKind::In(e, r) => ExprKind::In(Box::new(check(*e, src, notes)?), r),
        ExprKind::For(e, d) => ExprKind::For(Box::new(check(*e, src, notes)?), d),
        ExprKind::Seq { op, lhs, rhs, within } => ExprKind::Seq {
            op,
            lhs: Box::new(check(*lhs, src, notes)?),
            rhs: Box::new(check(*rhs, src, notes)?),
            within,
        },
        ExprKind::During(a, b) => {
            ExprKind::During(Box::new(check(*a, src, notes)?), Box::new(check(*b, src, notes)?))
        }
        and @ ExprKind::And(..) => return check_and(Expr::new(and, span), src, notes),
    };
    Ok(Expr::new(kind, span))
}

/// Flattens an `AND` chain; when some conjuncts are bare regions and others are not,
/// the others are joined with `AND` (in their order) and scoped to each region with `IN`.
fn check_and(expr: Expr, src: &str, notes: &mut Vec<Note>) -> Result<Expr, QueryError> {
    let span = expr.span;
    let mut conjuncts = Vec::new();
    flatten_and(expr, &mut conjuncts);
    let mut regions = Vec::new();
    let mut others = Vec::new();
    for c in conjuncts {
        match c.kind {
            ExprKind::RegionPresent(region) => regions.push(RegionRef { region, span: c.span }),
            _ => others.push(check(c, src, notes)?),
        }
    }
    if others.is_empty() {
        // Only regions: all of them are present; nothing to scope.
        let mut it = regions.into_iter().map(|r| Expr::new(ExprKind::RegionPresent(r.region), r.span));
        let first = it.next().expect("an AND has two operands");
        return Ok(it.fold(first, |a, b| {
            let s = a.span.to(b.span);
            Expr::new(ExprKind::And(Box::new(a), Box::new(b)), s)
        }));
    }
    let mut it = others.into_iter();
    let first = it.next().expect("non-empty");
    let mut e = it.fold(first, |a, b| {
        let s = a.span.to(b.span);
        Expr::new(ExprKind::And(Box::new(a), Box::new(b)), s)
    });
    for r in regions {
        notes.push(Note {
            span: r.span,
            message: format!(
                "the region `{0}` at column {1} is an operand of AND, so it scopes the other operands: \
                 `X AND {0}` is read as `X IN {0}`",
                r.region,
                column(src, r.span.start)
            ),
        });
        e = Expr::new(ExprKind::In(Box::new(e), r), span);
    }
    Ok(e)
}

fn flatten_and(expr: Expr, out: &mut Vec<Expr>) {
    match expr.kind {
        ExprKind::And(a, b) => {
            flatten_and(*a, out);
            flatten_and(*b, out);
        }
        kind => out.push(Expr::new(kind, expr.span)),
    }
}

fn comparison(
    attr: Attribute,
    cmp: Option<Comparison>,
    span: Span,
    src: &str,
) -> Result<Comparison, QueryError> {
    let col = column(src, span.start);
    match (attr.kind(), cmp) {
        (AttributeKind::Discrete, None) => {
            Ok(Comparison { op: CmpOp::Gt, value: DEFAULT_PROBABILITY, implicit: true })
        }
        (AttributeKind::Density, None) => {
            Ok(Comparison { op: CmpOp::Ge, value: DEFAULT_DENSITY_COUNT, implicit: true })
        }
        (AttributeKind::Continuous, None) => Err(QueryError::new(
            ErrorKind::BadComparison,
            span,
            format!("`{attr}` at column {col} needs a comparison"),
        )
        .with_help(format!("compare it with a value in {}, e.g. `{attr} > 10`", attr.unit()))),
        (AttributeKind::Discrete, Some(c)) if !(0.0..=1.0).contains(&c.value) => Err(QueryError::new(
            ErrorKind::BadComparison,
            span,
            format!(
                "`{attr}` at column {col} is a probability; its threshold must be between 0 and 1, not {}",
                c.value
            ),
        )),
        (_, Some(c)) => Ok(c),
    }
}
