//! Splits a query into tokens.

use super::error::{column, ErrorKind, QueryError};
use super::{CmpOp, Span};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Keyword {
    And,
    Or,
    Not,
    In,
    For,
    Then,
    Before,
    After,
    Within,
    During,
    While,
}

impl Keyword {
    fn parse(s: &str) -> Option<Keyword> {
        Some(match s.to_ascii_lowercase().as_str() {
            "and" => Keyword::And,
            "or" => Keyword::Or,
            "not" => Keyword::Not,
            "in" => Keyword::In,
            "for" => Keyword::For,
            "then" => Keyword::Then,
            "before" => Keyword::Before,
            "after" => Keyword::After,
            "within" => Keyword::Within,
            "during" => Keyword::During,
            "while" => Keyword::While,
            _ => return None,
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum TokKind {
    /// An attribute or region name (or anything else word-like); the text is the span.
    Word,
    Number(f64),
    /// A number with a unit, in milliseconds (not yet validated).
    Duration(f64),
    Cmp(CmpOp),
    LParen,
    RParen,
    Kw(Keyword),
    Eof,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Token {
    pub kind: TokKind,
    pub span: Span,
}

fn is_word_start(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_'
}

fn is_word_char(c: char) -> bool {
    is_word_start(c) || c == '-' || c == '.'
}

/// `digits [ "." digits ]` at the start of `s`: its length.
fn number_prefix(s: &str) -> usize {
    let b = s.as_bytes();
    let mut i = 0;
    while i < b.len() && b[i].is_ascii_digit() {
        i += 1;
    }
    if i == 0 {
        return 0;
    }
    if i + 1 < b.len() && b[i] == b'.' && b[i + 1].is_ascii_digit() {
        i += 1;
        while i < b.len() && b[i].is_ascii_digit() {
            i += 1;
        }
    }
    i
}

fn classify(word: &str) -> TokKind {
    if let Some(kw) = Keyword::parse(word) {
        return TokKind::Kw(kw);
    }
    let n = number_prefix(word);
    if n > 0 {
        let value: f64 = word[..n].parse().unwrap_or(f64::INFINITY);
        match word[n..].to_ascii_lowercase().as_str() {
            "" => return TokKind::Number(value),
            "s" => return TokKind::Duration(value * 1000.0),
            "ms" => return TokKind::Duration(value),
            _ => {}
        }
    }
    TokKind::Word
}

pub(crate) fn lex(src: &str) -> Result<Vec<Token>, QueryError> {
    let mut toks = Vec::new();
    let mut chars = src.char_indices().peekable();
    while let Some((i, c)) = chars.next() {
        if c.is_whitespace() {
            continue;
        }
        let one = |kind| Token { kind, span: Span::new(i, i + c.len_utf8()) };
        match c {
            '(' => toks.push(one(TokKind::LParen)),
            ')' => toks.push(one(TokKind::RParen)),
            '>' | '<' => {
                let eq = chars.next_if(|&(_, c)| c == '=').is_some();
                let op = match (c, eq) {
                    ('>', false) => CmpOp::Gt,
                    ('>', true) => CmpOp::Ge,
                    ('<', false) => CmpOp::Lt,
                    _ => CmpOp::Le,
                };
                toks.push(Token { kind: TokKind::Cmp(op), span: Span::new(i, i + 1 + usize::from(eq)) });
            }
            c if is_word_start(c) => {
                let mut end = i + 1;
                while let Some((j, c)) = chars.next_if(|&(_, c)| is_word_char(c)) {
                    end = j + c.len_utf8();
                }
                let word = &src[i..end];
                toks.push(Token { kind: classify(word), span: Span::new(i, end) });
            }
            _ => {
                let span = Span::new(i, i + c.len_utf8());
                let err = QueryError::new(
                    ErrorKind::UnexpectedChar,
                    span,
                    format!("unexpected character `{}` at column {}", c.escape_debug(), column(src, i)),
                );
                return Err(match c {
                    '=' | '!' => err.with_help("comparisons are `>`, `>=`, `<` and `<=`"),
                    '&' => err.with_help("write `AND`"),
                    '|' => err.with_help("write `OR`"),
                    '-' => err.with_help("numbers cannot be negative"),
                    _ => err,
                });
            }
        }
    }
    toks.push(Token { kind: TokKind::Eof, span: Span::new(src.len(), src.len()) });
    Ok(toks)
}
