//! Semantic check: fills in default thresholds and validates comparisons. A bare region
//! stays an operand of its own (`braking_for AND intersection`: a vehicle braking for
//! another at a place inside an intersection), composed per place like any other.

use super::error::{column, ErrorKind, QueryError};
use super::{CmpOp, Comparison, Expr, ExprKind, Note, Span, DEFAULT_DENSITY_COUNT, DEFAULT_PROBABILITY};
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
        ExprKind::And(a, b) => {
            let (a, b) = (check(*a, src, notes)?, check(*b, src, notes)?);
            for (x, other) in [(&a, &b), (&b, &a)] {
                if let Some(attr) = density_test(x) {
                    if density_test(other).is_none() {
                        notes.push(Note {
                            span: x.span,
                            message: format!(
                                "`{attr}` at column {} is a count over its region, not a property of one place: \
                                 the other side of this AND is composed per place and `{attr}` holds for the \
                                 whole frame (write `WHILE` to say so)",
                                column(src, x.span.start)
                            ),
                        });
                    }
                }
            }
            ExprKind::And(Box::new(a), Box::new(b))
        }
        ExprKind::While(a, b) => {
            ExprKind::While(Box::new(check(*a, src, notes)?), Box::new(check(*b, src, notes)?))
        }
    };
    Ok(Expr::new(kind, span))
}

/// The density attribute an expression tests, when it is a bare density test (possibly
/// scoped).
fn density_test(e: &Expr) -> Option<Attribute> {
    match &e.kind {
        ExprKind::Attr { attr, .. } if attr.kind() == AttributeKind::Density => Some(*attr),
        ExprKind::In(inner, _) => density_test(inner),
        _ => None,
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
