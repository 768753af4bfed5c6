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

mod interpret;
mod syntax;

use crate::error::NetError;
use crate::graph::NetDef;
#[cfg(doc)]
use crate::limits::{MAX_PARAM_VALUE, MAX_PROTOTXT_DEPTH};
use crate::limits::{MAX_PROTOTXT_BYTES, read_capped};
use interpret::interpret;
use syntax::Parser;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::*;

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
