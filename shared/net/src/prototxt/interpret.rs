//! The field tree interpreted as a Caffe network: layers (V2 `layer` and legacy V1 `layers`),
//! the network inputs, and each layer type's parameters, with errors naming file and layer and
//! size parameters bounded by [`MAX_PARAM_VALUE`].

use std::path::Path;

use super::syntax::{Field, Scalar, Value};
use crate::error::NetError;
use crate::graph::{
    ConvParams, InnerProductParams, Layer, LayerKind, LrnParams, NetDef, PoolMethod, PoolParams,
    RoundMode, Shape,
};
use crate::limits::MAX_PARAM_VALUE;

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

pub(super) fn interpret(top: &[Field], file: &Path) -> Result<NetDef, NetError> {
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
