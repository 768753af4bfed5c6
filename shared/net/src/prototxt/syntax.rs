//! The protobuf text format's syntax: a small hand-written tokenizer and the generic field
//! tree it builds (`name: value`, `name { }`, `name: { }`, `name < >`, `name: [a, b]`, `#`
//! comments), nesting bounded by [`MAX_PROTOTXT_DEPTH`].

use std::path::Path;

use crate::error::NetError;
use crate::limits::MAX_PROTOTXT_DEPTH;

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Ident(String),
    Num(String),
    Str(String),
    Punct(char),
}

#[derive(Clone, Debug, PartialEq)]
pub(super) enum Scalar {
    Ident(String),
    Num(String),
    Str(String),
}

#[derive(Clone, Debug)]
pub(super) enum Value {
    Scalar(Scalar),
    Msg(Vec<Field>),
}

#[derive(Clone, Debug)]
pub(super) struct Field {
    pub(super) name: String,
    pub(super) line: usize,
    pub(super) col: usize,
    pub(super) value: Value,
}

pub(super) struct Parser<'a> {
    chars: Vec<char>,
    pos: usize,
    line: usize,
    col: usize,
    file: &'a Path,
    peeked: Option<(Tok, usize, usize)>,
}

impl<'a> Parser<'a> {
    pub(super) fn new(text: &str, file: &'a Path) -> Self {
        Self { chars: text.chars().collect(), pos: 0, line: 1, col: 1, file, peeked: None }
    }

    fn err(&self, line: usize, col: usize, message: impl Into<String>) -> NetError {
        NetError::Syntax { file: self.file.to_owned(), line, col, message: message.into() }
    }

    fn bump(&mut self) -> Option<char> {
        let c = *self.chars.get(self.pos)?;
        self.pos += 1;
        if c == '\n' {
            self.line += 1;
            self.col = 1;
        } else {
            self.col += 1;
        }
        Some(c)
    }

    fn cur(&self) -> Option<char> {
        self.chars.get(self.pos).copied()
    }

    fn skip_space(&mut self) {
        while let Some(c) = self.cur() {
            if c.is_whitespace() {
                self.bump();
            } else if c == '#' {
                while let Some(c) = self.bump() {
                    if c == '\n' {
                        break;
                    }
                }
            } else {
                break;
            }
        }
    }

    /// Next token with its position, or None at end of input.
    fn next(&mut self) -> Result<Option<(Tok, usize, usize)>, NetError> {
        if let Some(t) = self.peeked.take() {
            return Ok(Some(t));
        }
        self.skip_space();
        let (line, col) = (self.line, self.col);
        let Some(c) = self.cur() else { return Ok(None) };
        let tok = if c.is_ascii_alphabetic() || c == '_' {
            let mut s = String::new();
            while let Some(c) =
                self.cur().filter(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == '.')
            {
                s.push(c);
                self.bump();
            }
            Tok::Ident(s)
        } else if c.is_ascii_digit() || c == '-' || c == '+' || c == '.' {
            let mut s = String::new();
            while let Some(c) =
                self.cur().filter(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '+'))
            {
                // a sign is only part of the number at its start or right after an exponent
                if matches!(c, '-' | '+') && !(s.is_empty() || s.ends_with(['e', 'E'])) {
                    break;
                }
                s.push(c);
                self.bump();
            }
            let body = s.trim_start_matches(['-', '+']);
            let body =
                body.strip_suffix(['f', 'F']).filter(|b| !b.contains(['x', 'X'])).unwrap_or(body);
            let ok = body.parse::<f64>().is_ok()
                || body.eq_ignore_ascii_case("inf")
                || body.eq_ignore_ascii_case("nan")
                || (body.starts_with("0x") && u64::from_str_radix(&body[2..], 16).is_ok());
            if !ok {
                return Err(self.err(line, col, format!("malformed number '{s}'")));
            }
            Tok::Num(s)
        } else if c == '"' || c == '\'' {
            self.bump();
            let mut s = String::new();
            loop {
                let Some(d) = self.bump() else {
                    return Err(self.err(line, col, "unterminated string"));
                };
                if d == c {
                    break;
                }
                if d == '\n' {
                    return Err(self.err(line, col, "unterminated string (newline inside quotes)"));
                }
                if d == '\\' {
                    let Some(e) = self.bump() else {
                        return Err(self.err(line, col, "unterminated string"));
                    };
                    s.push(match e {
                        'n' => '\n',
                        't' => '\t',
                        'r' => '\r',
                        other => other,
                    });
                } else {
                    s.push(d);
                }
            }
            Tok::Str(s)
        } else if matches!(c, '{' | '}' | '<' | '>' | ':' | '[' | ']' | ',' | ';') {
            self.bump();
            Tok::Punct(c)
        } else {
            return Err(self.err(line, col, format!("unexpected character '{c}'")));
        };
        Ok(Some((tok, line, col)))
    }

    fn peek(&mut self) -> Result<Option<&(Tok, usize, usize)>, NetError> {
        if self.peeked.is_none() {
            self.peeked = self.next()?;
        }
        Ok(self.peeked.as_ref())
    }

    /// Fields until `close` (or end of input for the top level); `depth` is the number of
    /// enclosing blocks, at most [`MAX_PROTOTXT_DEPTH`].
    pub(super) fn parse_message(
        &mut self,
        close: Option<(char, usize, usize)>,
        depth: usize,
    ) -> Result<Vec<Field>, NetError> {
        if depth > MAX_PROTOTXT_DEPTH {
            let (l, c) = close.map_or((self.line, self.col), |(_, l, c)| (l, c));
            return Err(self.err(
                l,
                c,
                format!("blocks nested more than {MAX_PROTOTXT_DEPTH} deep (docs/LIMITS.md)"),
            ));
        }
        let mut fields = Vec::new();
        loop {
            let Some((tok, line, col)) = self.next()? else {
                if let Some((c, l, k)) = close {
                    return Err(self.err(
                        self.line,
                        self.col,
                        format!("end of file: missing '{c}' closing the block opened at {l}:{k}"),
                    ));
                }
                return Ok(fields);
            };
            let name = match tok {
                Tok::Punct(c) if Some(c) == close.map(|c| c.0) => return Ok(fields),
                Tok::Punct(',' | ';') => continue,
                Tok::Ident(s) => s,
                other => {
                    return Err(self.err(
                        line,
                        col,
                        format!("expected a field name, found {}", describe(&other)),
                    ));
                }
            };
            let mut colon = false;
            if let Some((Tok::Punct(':'), _, _)) = self.peek()? {
                self.next()?;
                colon = true;
            }
            let Some((tok, vl, vc)) = self.next()? else {
                return Err(self.err(
                    self.line,
                    self.col,
                    format!("end of file: field '{name}' has no value"),
                ));
            };
            match tok {
                Tok::Punct(open @ ('{' | '<')) => {
                    let close_c = if open == '{' { '}' } else { '>' };
                    let body = self.parse_message(Some((close_c, vl, vc)), depth + 1)?;
                    fields.push(Field { name, line, col, value: Value::Msg(body) });
                }
                Tok::Punct('[') if colon => {
                    // list of scalars or messages
                    loop {
                        let Some((t, l, c)) = self.next()? else {
                            return Err(self.err(vl, vc, "unterminated list"));
                        };
                        match t {
                            Tok::Punct(']') => break,
                            Tok::Punct(',') => continue,
                            Tok::Punct(o @ ('{' | '<')) => {
                                let cc = if o == '{' { '}' } else { '>' };
                                let body = self.parse_message(Some((cc, l, c)), depth + 1)?;
                                fields.push(Field {
                                    name: name.clone(),
                                    line: l,
                                    col: c,
                                    value: Value::Msg(body),
                                });
                            }
                            t => {
                                let s = scalar(t).ok_or_else(|| {
                                    self.err(l, c, "expected a value in the list")
                                })?;
                                fields.push(Field {
                                    name: name.clone(),
                                    line: l,
                                    col: c,
                                    value: Value::Scalar(s),
                                });
                            }
                        }
                    }
                }
                t if colon => {
                    let Some(mut s) = scalar(t.clone()) else {
                        return Err(self.err(
                            vl,
                            vc,
                            format!("expected a value for '{name}', found {}", describe(&t)),
                        ));
                    };
                    // adjacent string literals concatenate
                    if let Scalar::Str(acc) = &mut s {
                        while let Some((Tok::Str(_), _, _)) = self.peek()? {
                            if let Some((Tok::Str(more), _, _)) = self.next()? {
                                acc.push_str(&more);
                            }
                        }
                    }
                    fields.push(Field { name, line, col, value: Value::Scalar(s) });
                }
                t => {
                    return Err(self.err(
                        vl,
                        vc,
                        format!(
                            "expected ':' or '{{' after field name '{name}', found {}",
                            describe(&t)
                        ),
                    ));
                }
            }
        }
    }
}

fn scalar(t: Tok) -> Option<Scalar> {
    match t {
        Tok::Ident(s) => Some(Scalar::Ident(s)),
        Tok::Num(s) => Some(Scalar::Num(s)),
        Tok::Str(s) => Some(Scalar::Str(s)),
        Tok::Punct(_) => None,
    }
}

fn describe(t: &Tok) -> String {
    match t {
        Tok::Ident(s) => format!("'{s}'"),
        Tok::Num(s) => format!("number {s}"),
        Tok::Str(s) => format!("string \"{s}\""),
        Tok::Punct(c) => format!("'{c}'"),
    }
}
