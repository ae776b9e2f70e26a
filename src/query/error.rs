//! Query errors: a kind, a message, a span and an optional hint, rendered with a caret
//! line under the offending text.

use std::fmt;

use super::Span;

/// What went wrong, for callers that branch on it; the text is in [`QueryError::message`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The query is empty or only whitespace.
    Empty,
    /// Longer than [`super::MAX_QUERY_BYTES`].
    TooLong,
    /// Nested deeper than [`super::MAX_DEPTH`].
    TooDeep,
    /// More than [`super::MAX_OPERANDS`] operands.
    TooManyOperands,
    /// A character that starts no token.
    UnexpectedChar,
    /// A token where the grammar expects something else.
    Syntax,
    /// A `(` without its `)`.
    UnclosedParen,
    /// A `)` without its `(`.
    UnmatchedParen,
    /// A name that is neither an attribute nor a region.
    UnknownName,
    /// A name after `IN` that is not a region.
    UnknownRegion,
    /// A malformed or out-of-range number or duration.
    BadValue,
    /// A comparison that does not fit the attribute (missing, out of range, on a region).
    BadComparison,
}

/// An error in a query, located by a byte span of the query text.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct QueryError {
    pub kind: ErrorKind,
    pub message: String,
    pub span: Span,
    /// A hint such as "did you mean `four_way`?".
    pub help: Option<String>,
}

impl QueryError {
    pub fn new(kind: ErrorKind, span: Span, message: impl Into<String>) -> QueryError {
        QueryError { kind, message: message.into(), span, help: None }
    }

    pub fn with_help(mut self, help: impl Into<String>) -> QueryError {
        self.help = Some(help.into());
        self
    }

    /// Shows the query with a caret line under the span, then the message and hint:
    ///
    /// ```text
    /// error: unknown attribute `fourway`
    ///   | braking AND fourway
    ///   |             ^^^^^^^
    ///   = help: did you mean `four_way`?
    /// ```
    pub fn render(&self, query: &str) -> String {
        let mut out = format!("error: {}\n", self.message);
        out.push_str(&render_caret(query, self.span));
        if let Some(help) = &self.help {
            out.push_str("  = help: ");
            out.push_str(help);
            out.push('\n');
        }
        out
    }
}

/// The `  | query` and `  | ^^^` lines for `span` (control characters shown as spaces so
/// that the carets line up; columns count chars).
pub(crate) fn render_caret(query: &str, span: Span) -> String {
    let shown: String = query.chars().map(|c| if c.is_control() { ' ' } else { c }).collect();
    let start = column(query, span.start) - 1;
    let end = (column(query, span.end.max(span.start)) - 1).max(start + 1);
    format!("  | {shown}\n  | {}{}\n", " ".repeat(start), "^".repeat(end - start))
}

/// The 1-based char column of byte offset `byte` (clamped to the query, and rounded down
/// to a char boundary).
pub fn column(query: &str, byte: usize) -> usize {
    let mut b = byte.min(query.len());
    while !query.is_char_boundary(b) {
        b -= 1;
    }
    query[..b].chars().count() + 1
}

impl fmt::Display for QueryError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)?;
        if let Some(help) = &self.help {
            write!(f, " ({help})")?;
        }
        Ok(())
    }
}

impl std::error::Error for QueryError {}
