//! The query language front end: lexer, parser, syntax tree, semantic check and error
//! rendering. The language is specified in `GRAMMAR.md` at the repository root.
//!
//! ```
//! let q = sdvsearch::query::parse("braking AND 4-way FOR 2s").unwrap();
//! assert_eq!(q.to_string(), "(braking > 0.5 AND (four_way > 0.5 FOR 2s))");
//! ```

mod ast;
mod check;
mod error;
pub mod eval;
mod lexer;
mod parser;
pub mod plan;

use std::fmt;

use crate::labels::Region;

pub use ast::{CmpOp, Comparison, Duration, Expr, ExprKind, RegionRef, SeqOp, Span};
pub use error::{column, ErrorKind, QueryError};
pub use parser::parse_syntax;
pub use plan::{Plan, Support};

/// Longest accepted query, in bytes.
pub const MAX_QUERY_BYTES: usize = 4096;
/// Deepest accepted nesting of parentheses, `NOT` and `IN`.
pub const MAX_DEPTH: usize = 64;
/// Most operands (attribute and region names) in one query.
pub const MAX_OPERANDS: usize = 256;
/// Longest accepted duration (24 h), in milliseconds.
pub const MAX_DURATION_MS: u64 = 24 * 3600 * 1000;
/// Threshold of a bare discrete attribute: `braking` means `braking > 0.5`.
pub const DEFAULT_PROBABILITY: f64 = 0.5;
/// Count of a bare density: `pedestrian_density` means `pedestrian_density >= 1`.
pub const DEFAULT_DENSITY_COUNT: f64 = 1.0;

/// Something the semantic check did that the user may want to know (shown by `--explain`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Note {
    pub span: Span,
    pub message: String,
}

impl Note {
    /// The query with a caret line under the span, then the note.
    pub fn render(&self, query: &str) -> String {
        format!("note: {}\n{}", self.message, error::render_caret(query, self.span))
    }
}

/// A checked query: every attribute has an explicit comparison and region operands of
/// `AND` have become `IN` scopes.
#[derive(Clone, Debug, PartialEq)]
pub struct Query {
    pub expr: Expr,
    pub notes: Vec<Note>,
}

/// Lexes, parses and checks a query.
pub fn parse(query: &str) -> Result<Query, QueryError> {
    let expr = parse_syntax(query)?;
    let mut notes = Vec::new();
    let expr = check::check(expr, query, &mut notes)?;
    Ok(Query { expr, notes })
}

impl fmt::Display for Query {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.expr.fmt(f)
    }
}
