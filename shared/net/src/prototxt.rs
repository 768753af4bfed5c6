//! Caffe `deploy.prototxt` parser: protobuf text format read by a small hand-written tokenizer
//! into a generic field tree, then interpreted as a [`NetDef`].
//!
//! Accepted: `layer { }` (V2, string types) and legacy `layers { }` (V1, enum types such as
//! `CONVOLUTION`), the network input as `input:` + `input_dim:` / `input_shape { dim }` or as an
//! `Input` layer, and `name: value`, `name { }`, `name: { }`, `name < >`, `name: [a, b]` field
//! forms with `#` comments. Fields we do not use (fillers, `param`, `lr_mult`...) are skipped;
//! an unknown layer type, or a parameter value we cannot honour (dilation, `WITHIN_CHANNEL` LRN,
//! stochastic pooling, concat on another axis), is an error naming the file and layer. Layers
//! restricted to the TRAIN phase by `include { phase: TRAIN }` are left out.
//!
//! Hostile input is bounded (`docs/LIMITS.md`): at most [`MAX_PROTOTXT_BYTES`] of text, blocks
//! nested at most [`MAX_PROTOTXT_DEPTH`] deep, and no size parameter above [`MAX_PARAM_VALUE`].

use std::path::Path;

use crate::error::NetError;
use crate::graph::{
    ConvParams, InnerProductParams, Layer, LayerKind, LrnParams, NetDef, PoolMethod, PoolParams,
    RoundMode, Shape,
};
use crate::limits::{MAX_PARAM_VALUE, MAX_PROTOTXT_BYTES, MAX_PROTOTXT_DEPTH, read_capped};

/// Read and parse a prototxt file, then check that its graph fits together (shape inference).
pub fn load_prototxt(path: &Path) -> Result<NetDef, NetError> {
    let bytes = read_capped(path, MAX_PROTOTXT_BYTES as u64, "prototxt")?;
    let text = String::from_utf8(bytes).map_err(|_| NetError::Io {
        file: path.to_owned(),
        source: std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            "stream did not contain valid UTF-8",
        ),
    })?;
    let net = parse_prototxt(&text, path)?;
    net.blob_shapes().map_err(|e| e.in_file(path))?;
    Ok(net)
}

/// Parse prototxt text; `file` is only used in error messages. Does not run shape inference.
pub fn parse_prototxt(text: &str, file: &Path) -> Result<NetDef, NetError> {
    if text.len() > MAX_PROTOTXT_BYTES {
        return Err(NetError::TooLarge {
            file: file.to_owned(),
            what: "prototxt".into(),
            size: text.len() as u64,
            limit: MAX_PROTOTXT_BYTES as u64,
        });
    }
    let fields = Parser::new(text, file).parse_message(None, 0)?;
    interpret(&fields, file)
}

// ---------------------------------------------------------------------------------------------
// Tokenizer and generic tree

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Ident(String),
    Num(String),
    Str(String),
    Punct(char),
}

#[derive(Clone, Debug, PartialEq)]
enum Scalar {
    Ident(String),
    Num(String),
    Str(String),
}

#[derive(Clone, Debug)]
enum Value {
    Scalar(Scalar),
    Msg(Vec<Field>),
}

#[derive(Clone, Debug)]
struct Field {
    name: String,
    line: usize,
    col: usize,
    value: Value,
}

struct Parser<'a> {
    chars: Vec<char>,
    pos: usize,
    line: usize,
    col: usize,
    file: &'a Path,
    peeked: Option<(Tok, usize, usize)>,
}

impl<'a> Parser<'a> {
    fn new(text: &str, file: &'a Path) -> Self {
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
    fn parse_message(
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

// ---------------------------------------------------------------------------------------------
// Interpretation

/// Typed access to one message's fields, with errors naming file and layer.
struct Msg<'a> {
    fields: &'a [Field],
    file: &'a Path,
    layer: &'a str,
}

impl<'a> Msg<'a> {
    fn err(&self, problem: impl Into<String>) -> NetError {
        NetError::Definition {
            file: self.file.to_owned(),
            layer: self.layer.to_owned(),
            problem: problem.into(),
        }
    }
    fn all(&self, name: &'a str) -> impl Iterator<Item = &'a Field> + 'a {
        self.fields.iter().filter(move |f| f.name == name)
    }
    fn last(&self, name: &str) -> Option<&'a Field> {
        self.fields.iter().rev().find(|f| f.name == name)
    }
    fn sub(&self, name: &str) -> Result<Option<Msg<'a>>, NetError> {
        match self.last(name) {
            None => Ok(None),
            Some(Field { value: Value::Msg(m), .. }) => {
                Ok(Some(Msg { fields: m, file: self.file, layer: self.layer }))
            }
            Some(f) => {
                Err(self.err(format!("{}:{}: '{name}' must be a {{ }} block", f.line, f.col)))
            }
        }
    }
    fn scalar_text(&self, f: &'a Field) -> Result<&'a str, NetError> {
        match &f.value {
            Value::Scalar(Scalar::Ident(s) | Scalar::Num(s) | Scalar::Str(s)) => Ok(s),
            Value::Msg(_) => Err(self
                .err(format!("{}:{}: '{}' must be a value, not a block", f.line, f.col, f.name))),
        }
    }
    fn string(&self, name: &str) -> Result<Option<String>, NetError> {
        self.last(name).map(|f| self.scalar_text(f).map(str::to_owned)).transpose()
    }
    fn strings(&self, name: &'a str) -> Result<Vec<String>, NetError> {
        self.all(name).map(|f| self.scalar_text(f).map(str::to_owned)).collect()
    }
    fn parse_uint(&self, f: &'a Field) -> Result<usize, NetError> {
        let s = self.scalar_text(f)?;
        let v = s.parse::<usize>().map_err(|_| {
            self.err(format!(
                "{}:{}: '{}' must be a non-negative integer, found '{s}'",
                f.line, f.col, f.name
            ))
        })?;
        if v > MAX_PARAM_VALUE {
            return Err(self.err(format!(
                "{}:{}: '{}' is {v}, larger than the limit of {MAX_PARAM_VALUE} (docs/LIMITS.md)",
                f.line, f.col, f.name
            )));
        }
        Ok(v)
    }
    fn uint(&self, name: &str) -> Result<Option<usize>, NetError> {
        self.last(name).map(|f| self.parse_uint(f)).transpose()
    }
    fn uints(&self, name: &'a str) -> Result<Vec<usize>, NetError> {
        self.all(name).map(|f| self.parse_uint(f)).collect()
    }
    fn float(&self, name: &str) -> Result<Option<f32>, NetError> {
        let Some(f) = self.last(name) else { return Ok(None) };
        let s = self.scalar_text(f)?;
        let body = s.strip_suffix(['f', 'F']).unwrap_or(s);
        let v = body.parse::<f32>().map_err(|_| {
            self.err(format!("{}:{}: '{name}' must be a number, found '{s}'", f.line, f.col))
        })?;
        if !v.is_finite() {
            return Err(
                self.err(format!("{}:{}: '{name}' must be finite, found '{s}'", f.line, f.col))
            );
        }
        Ok(Some(v))
    }
    fn boolean(&self, name: &str) -> Result<Option<bool>, NetError> {
        let Some(f) = self.last(name) else { return Ok(None) };
        match self.scalar_text(f)? {
            "true" | "True" | "t" | "1" => Ok(Some(true)),
            "false" | "False" | "f" | "0" => Ok(Some(false)),
            s => Err(self
                .err(format!("{}:{}: '{name}' must be true or false, found '{s}'", f.line, f.col))),
        }
    }
    /// An enum field (identifier, or its number).
    fn enum_ident(&self, name: &str) -> Result<Option<String>, NetError> {
        self.string(name)
    }
}

fn interpret(top: &[Field], file: &Path) -> Result<NetDef, NetError> {
    let root = Msg { fields: top, file, layer: "" };
    let name = root.string("name")?.unwrap_or_default();
    let mut layers = Vec::new();

    // Legacy network inputs: `input: "data"` with `input_dim` x4 per input, or `input_shape`.
    let inputs = root.strings("input")?;
    let dims = root.uints("input_dim")?;
    let shapes: Vec<Msg> = root
        .all("input_shape")
        .filter_map(|f| match &f.value {
            Value::Msg(m) => Some(Msg { fields: m, file, layer: "" }),
            Value::Scalar(_) => None,
        })
        .collect();
    for (k, input) in inputs.iter().enumerate() {
        let d: Vec<usize> = if let Some(s) = shapes.get(k) {
            s.uints("dim")?
        } else {
            dims.get(k * 4..k * 4 + 4).map(<[usize]>::to_vec).ok_or_else(|| NetError::Definition {
                file: file.to_owned(),
                layer: input.clone(),
                problem: format!("input '{input}' needs 4 input_dim values (N, C, H, W) or an input_shape; found {} input_dim values", dims.len()),
            })?
        };
        let shape = dims_to_shape(&d).map_err(|problem| NetError::Definition {
            file: file.to_owned(),
            layer: input.clone(),
            problem,
        })?;
        layers.push(Layer {
            name: input.clone(),
            kind: LayerKind::Input(shape),
            bottoms: vec![],
            tops: vec![input.clone()],
        });
    }

    for f in top {
        let v1 = match f.name.as_str() {
            "layer" => false,
            "layers" => true,
            _ => continue,
        };
        let Value::Msg(body) = &f.value else {
            return Err(NetError::Syntax {
                file: file.to_owned(),
                line: f.line,
                col: f.col,
                message: format!("'{}' must be a {{ }} block", f.name),
            });
        };
        if let Some(l) = interpret_layer(body, file, v1, f.line)? {
            layers.push(l);
        }
    }
    Ok(NetDef { name, layers })
}

fn dims_to_shape(d: &[usize]) -> Result<Shape, String> {
    match d {
        [_, c, h, w] => Ok(Shape::new(*c, *h, *w)),
        [c, h, w] => Ok(Shape::new(*c, *h, *w)),
        [_, c] => Ok(Shape::new(*c, 1, 1)),
        _ => Err(format!("input shape {d:?} must have 2 to 4 dimensions (N, C, H, W)")),
    }
}

/// Map a V1 enum layer type to the V2 type string.
fn v1_type(t: &str) -> Option<&'static str> {
    Some(match t {
        "CONVOLUTION" => "Convolution",
        "RELU" => "ReLU",
        "POOLING" => "Pooling",
        "LRN" => "LRN",
        "INNER_PRODUCT" => "InnerProduct",
        "CONCAT" => "Concat",
        "DROPOUT" => "Dropout",
        "SOFTMAX" => "Softmax",
        "SPLIT" => "Split",
        _ => return None,
    })
}

fn interpret_layer(
    body: &[Field],
    file: &Path,
    v1: bool,
    line: usize,
) -> Result<Option<Layer>, NetError> {
    let probe = Msg { fields: body, file, layer: "" };
    let name = probe.string("name")?.unwrap_or_else(|| format!("<unnamed layer at line {line}>"));
    let m = Msg { fields: body, file, layer: &name };

    // phase filter: keep layers included in TEST or unrestricted
    if let Some(inc) = m.sub("include")?
        && inc.enum_ident("phase")?.as_deref() == Some("TRAIN")
    {
        return Ok(None);
    }
    let raw_type = m.string("type")?.ok_or_else(|| m.err("has no 'type'"))?;
    let ty: String = if v1 {
        match v1_type(&raw_type) {
            Some(t) => t.to_owned(),
            None if raw_type.chars().any(|c| c.is_ascii_lowercase()) => raw_type.clone(),
            None => return Err(m.err(format!("unsupported V1 layer type {raw_type}"))),
        }
    } else {
        raw_type.clone()
    };
    let bottoms = m.strings("bottom")?;
    let tops = m.strings("top")?;

    let kind = match ty.as_str() {
        "Input" => {
            let p = m
                .sub("input_param")?
                .ok_or_else(|| m.err("Input layer needs input_param { shape { dim ... } }"))?;
            let s =
                p.sub("shape")?.ok_or_else(|| m.err("input_param needs a shape { dim ... }"))?;
            LayerKind::Input(dims_to_shape(&s.uints("dim")?).map_err(|e| m.err(e))?)
        }
        "Convolution" => LayerKind::Convolution(conv_params(&m)?),
        "ReLU" => {
            let slope = match m.sub("relu_param")? {
                Some(p) => p.float("negative_slope")?.unwrap_or(0.0),
                None => 0.0,
            };
            LayerKind::ReLU { negative_slope: slope }
        }
        "LRN" => {
            let p = m.sub("lrn_param")?;
            let get = |n: &str, d: f32| -> Result<f32, NetError> {
                Ok(match &p {
                    Some(p) => p.float(n)?.unwrap_or(d),
                    None => d,
                })
            };
            if let Some(p) = &p
                && let Some(r) = p.enum_ident("norm_region")?
                && r != "ACROSS_CHANNELS"
                && r != "0"
            {
                return Err(
                    m.err(format!("LRN norm_region {r} is not supported (only ACROSS_CHANNELS)"))
                );
            }
            let local_size = match &p {
                Some(p) => p.uint("local_size")?.unwrap_or(5),
                None => 5,
            };
            LayerKind::Lrn(LrnParams {
                local_size,
                alpha: get("alpha", 1.0)?,
                beta: get("beta", 0.75)?,
                k: get("k", 1.0)?,
            })
        }
        "Pooling" => LayerKind::Pooling(pool_params(&m)?),
        "InnerProduct" => {
            let p = m
                .sub("inner_product_param")?
                .ok_or_else(|| m.err("InnerProduct needs inner_product_param { num_output }"))?;
            if let Some(a) = p.uint("axis")?
                && a != 1
            {
                return Err(m.err(format!("InnerProduct axis {a} is not supported (only 1)")));
            }
            if p.boolean("transpose")? == Some(true) {
                return Err(m.err("InnerProduct transpose: true is not supported"));
            }
            LayerKind::InnerProduct(InnerProductParams {
                num_output: p
                    .uint("num_output")?
                    .ok_or_else(|| m.err("inner_product_param has no num_output"))?,
                bias_term: p.boolean("bias_term")?.unwrap_or(true),
            })
        }
        "Concat" => {
            if let Some(p) = m.sub("concat_param")? {
                let axis = match p.string("axis")? {
                    Some(a) => Some(a),
                    None => p.string("concat_dim")?,
                };
                if let Some(a) = axis
                    && a != "1"
                    && a != "-3"
                {
                    return Err(
                        m.err(format!("Concat axis {a} is not supported (only channels, axis 1)"))
                    );
                }
            }
            LayerKind::Concat
        }
        "Dropout" => LayerKind::Dropout,
        "Softmax" => {
            if let Some(p) = m.sub("softmax_param")?
                && let Some(a) = p.string("axis")?
                && a != "1"
                && a != "-3"
            {
                return Err(
                    m.err(format!("Softmax axis {a} is not supported (only channels, axis 1)"))
                );
            }
            LayerKind::Softmax
        }
        "BatchNorm" => {
            let eps = match m.sub("batch_norm_param")? {
                Some(p) => p.float("eps")?.unwrap_or(1e-5),
                None => 1e-5,
            };
            LayerKind::BatchNorm { eps }
        }
        "Scale" => {
            let p = m.sub("scale_param")?;
            if let Some(p) = &p
                && (p.uint("axis")?.is_some_and(|a| a != 1)
                    || p.uint("num_axes")?.is_some_and(|n| n != 1))
            {
                return Err(m.err("Scale is supported per channel only (axis 1, num_axes 1)"));
            }
            if bottoms.len() > 1 {
                return Err(
                    m.err("Scale with a second bottom (scale taken from a blob) is not supported")
                );
            }
            let bias_term = match &p {
                Some(p) => p.boolean("bias_term")?.unwrap_or(false),
                None => false,
            };
            LayerKind::Scale { bias_term }
        }
        other => {
            return Err(m.err(format!(
                "unknown layer type '{other}' (supported: Input, Convolution, ReLU, LRN, Pooling, InnerProduct, Concat, Dropout, Softmax, BatchNorm, Scale)"
            )));
        }
    };
    Ok(Some(Layer { name, kind, bottoms, tops }))
}

/// `(h, w)` from a repeated field given once (square) or twice, overridden by `name_h`/`name_w`.
fn hw(p: &Msg, base: &str, default: usize) -> Result<(usize, usize), NetError> {
    let v = p.uints(match base {
        "kernel" => "kernel_size",
        "stride" => "stride",
        _ => "pad",
    })?;
    let (mut h, mut w) = match v.as_slice() {
        [] => (default, default),
        [x] => (*x, *x),
        [a, b] => (*a, *b),
        _ => return Err(p.err(format!("{base}: {} values given, expected 1 or 2", v.len()))),
    };
    if let Some(x) = p.uint(&format!("{base}_h"))? {
        h = x;
    }
    if let Some(x) = p.uint(&format!("{base}_w"))? {
        w = x;
    }
    Ok((h, w))
}

fn conv_params(m: &Msg) -> Result<ConvParams, NetError> {
    let p =
        m.sub("convolution_param")?.ok_or_else(|| m.err("Convolution needs convolution_param"))?;
    let num_output =
        p.uint("num_output")?.ok_or_else(|| m.err("convolution_param has no num_output"))?;
    let (kernel_h, kernel_w) = hw(&p, "kernel", 0)?;
    if kernel_h == 0 || kernel_w == 0 {
        return Err(m.err("convolution_param needs kernel_size (or kernel_h and kernel_w)"));
    }
    let (stride_h, stride_w) = hw(&p, "stride", 1)?;
    let (pad_h, pad_w) = hw(&p, "pad", 0)?;
    if let Some(d) = p.uints("dilation")?.into_iter().find(|&d| d != 1) {
        return Err(m.err(format!("dilation {d} is not supported (only 1)")));
    }
    if let Some(a) = p.uint("axis")?
        && a != 1
    {
        return Err(m.err(format!("Convolution axis {a} is not supported")));
    }
    Ok(ConvParams {
        num_output,
        kernel_h,
        kernel_w,
        stride_h,
        stride_w,
        pad_h,
        pad_w,
        group: p.uint("group")?.unwrap_or(1),
        bias_term: p.boolean("bias_term")?.unwrap_or(true),
    })
}

fn pool_params(m: &Msg) -> Result<PoolParams, NetError> {
    let p = m.sub("pooling_param")?.ok_or_else(|| m.err("Pooling needs pooling_param"))?;
    let method = match p.enum_ident("pool")?.as_deref() {
        None | Some("MAX") | Some("0") => PoolMethod::Max,
        Some("AVE") | Some("1") => PoolMethod::Ave,
        Some(other) => {
            return Err(m.err(format!("pooling method {other} is not supported (MAX or AVE)")));
        }
    };
    let global = p.boolean("global_pooling")?.unwrap_or(false);
    let (kernel_h, kernel_w) = hw(&p, "kernel", 0)?;
    if !global && (kernel_h == 0 || kernel_w == 0) {
        return Err(m.err(
            "pooling_param needs kernel_size (or kernel_h and kernel_w) unless global_pooling",
        ));
    }
    let (stride_h, stride_w) = hw(&p, "stride", 1)?;
    let (pad_h, pad_w) = hw(&p, "pad", 0)?;
    let round = match p.enum_ident("round_mode")?.as_deref() {
        None | Some("CEIL") | Some("0") => RoundMode::Ceil,
        Some("FLOOR") | Some("1") => RoundMode::Floor,
        Some(other) => {
            return Err(m.err(format!("round_mode {other} is not supported (CEIL or FLOOR)")));
        }
    };
    Ok(PoolParams { method, kernel_h, kernel_w, stride_h, stride_w, pad_h, pad_w, global, round })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<NetDef, NetError> {
        parse_prototxt(s, Path::new("t.prototxt"))
    }

    const SMALL: &str = r#"
name: "tiny"  # comment
input: "data"
input_dim: 1 input_dim: 3 input_dim: 10 input_dim: 10
layers { name: "conv1" type: CONVOLUTION bottom: "data" top: "conv1"
  blobs_lr: 1 convolution_param { num_output: 4 kernel_size: 3 pad: 1 group: 1 weight_filler { type: "gaussian" std: 0.01 } } }
layers { name: "relu1" type: RELU bottom: "conv1" top: "conv1" }
layer { name: "bn" type: "BatchNorm" bottom: "conv1" top: "conv1" batch_norm_param { eps: 1e-3 } }
layer { name: "sc" type: "Scale" bottom: "conv1" top: "conv1" scale_param { bias_term: true } }
layer { name: "lrelu" type: "ReLU" bottom: "conv1" top: "conv1" relu_param { negative_slope: 0.55 } }
layer { name: "pool" type: "Pooling" bottom: "conv1" top: "pool" pooling_param: { pool: AVE kernel_h: 3 kernel_w: 2 stride: 2 round_mode: FLOOR } }
layer { name: "gp" type: "Pooling" bottom: "pool" top: "gp" pooling_param < pool: AVE global_pooling: true > }
layer { name: "fc" type: "InnerProduct" bottom: "gp" top: "fc" inner_product_param { num_output: 5 bias_term: false } }
layer { name: "drop" type: "Dropout" bottom: "fc" top: "fc" include { phase: TRAIN } }
layer { name: "prob" type: "Softmax" bottom: "fc" top: "prob" }
"#;

    #[test]
    fn parses_mixed_forms() {
        let net = parse(SMALL).expect("parse");
        assert_eq!(net.name, "tiny");
        let names: Vec<&str> = net.layers.iter().map(|l| l.name.as_str()).collect();
        assert_eq!(
            names,
            ["data", "conv1", "relu1", "bn", "sc", "lrelu", "pool", "gp", "fc", "prob"]
        );
        assert_eq!(net.layers[0].kind, LayerKind::Input(Shape::new(3, 10, 10)));
        let LayerKind::Convolution(c) = &net.layers[1].kind else { panic!("conv") };
        assert_eq!((c.num_output, c.kernel_h, c.pad_w, c.bias_term), (4, 3, 1, true));
        assert_eq!(net.layers[3].kind, LayerKind::BatchNorm { eps: 1e-3 });
        assert_eq!(net.layers[4].kind, LayerKind::Scale { bias_term: true });
        assert_eq!(net.layers[5].kind, LayerKind::ReLU { negative_slope: 0.55 });
        let LayerKind::Pooling(p) = &net.layers[6].kind else { panic!("pool") };
        assert_eq!(
            (p.method, p.kernel_h, p.kernel_w, p.stride_w, p.round),
            (PoolMethod::Ave, 3, 2, 2, RoundMode::Floor)
        );
        let LayerKind::Pooling(p) = &net.layers[7].kind else { panic!("pool") };
        assert!(p.global);
        let s = net.blob_shapes().expect("shapes");
        assert_eq!(s.blob("pool"), Some(Shape::new(4, 4, 5)));
        assert_eq!(s.blob("gp"), Some(Shape::new(4, 1, 1)));
        assert_eq!(s.blob("prob"), Some(Shape::new(5, 1, 1)));
    }

    fn syntax_pos(s: &str) -> (usize, usize, String) {
        match parse(s) {
            Err(NetError::Syntax { line, col, message, .. }) => (line, col, message),
            other => panic!("expected a syntax error, got {other:?}"),
        }
    }

    #[test]
    fn syntax_errors_report_line_and_column() {
        let (l, c, _) = syntax_pos("name: \"x\"\nlayer {\n  name \"a\"\n}\n");
        assert_eq!((l, c), (3, 8));
        let (l, c, m) = syntax_pos("layer {\n  name: \"a\"\n");
        assert_eq!(l, 3);
        assert!(m.contains("2:7") || m.contains("1:7"), "{m}");
        let _ = c;
        let (l, c, _) = syntax_pos("layer { name: \"a\n\" }");
        assert_eq!((l, c), (1, 15));
        let (l, c, _) = syntax_pos("a: 1\n  b: 1.2.3");
        assert_eq!((l, c), (2, 6));
        let (l, c, _) = syntax_pos("a: 1\n}\n");
        assert_eq!((l, c), (2, 1));
        let err = parse("layer {\n  name: \"a\"\n  $\n}").expect_err("bad char");
        assert!(err.to_string().starts_with("t.prototxt:3:3: syntax error"), "{err}");
    }

    #[test]
    fn definition_errors_name_layer() {
        let e = parse(r#"layer { name: "x" type: "Deconvolution" }"#).expect_err("unknown type");
        assert!(e.to_string().contains("'x'") && e.to_string().contains("Deconvolution"), "{e}");
        let e = parse(r#"layer { name: "c" type: "Convolution" convolution_param { num_output: 2 kernel_size: 3 dilation: 2 } }"#)
            .expect_err("dilation");
        assert!(e.to_string().contains("dilation"), "{e}");
        let e =
            parse(r#"layer { name: "n" type: "LRN" lrn_param { norm_region: WITHIN_CHANNEL } }"#)
                .expect_err("lrn");
        assert!(e.to_string().contains("WITHIN_CHANNEL"), "{e}");
        let e = parse(r#"layer { name: "c" type: "Convolution" convolution_param { num_output: x kernel_size: 3 } }"#)
            .expect_err("bad int");
        assert!(e.to_string().contains("num_output"), "{e}");
        let e = parse("input: \"data\"\ninput_dim: 1\n").expect_err("input dims");
        assert!(e.to_string().contains("input_dim"), "{e}");
    }
}
