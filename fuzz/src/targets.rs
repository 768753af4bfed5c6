//! The parsers under test, their seed inputs and their entry points. Each entry point runs what
//! loading such a file runs (parse, then shape inference / weight checks), discards the result,
//! and reports an error that does not name the file as a finding.

use std::path::Path;

use dejavu_index::{DurableMap, FlushPolicy, MapFile, MapSpec};
use dejavu_net::caffemodel::{
    encode_caffemodel, mean_from_binaryproto, pb, weights_from_caffemodel,
};
use dejavu_net::{BlobShapes, NetDef, Weights, param_specs, parse_prototxt};
use prost::Message;

/// The name every input is given; every error must contain it.
pub const FILE: &str = "fuzz-input";

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Parser {
    Prototxt,
    Caffemodel,
    Safetensors,
    Mapfile,
    /// The message headers read from shared memory (`dejavu_protocol::messages`).
    Headers,
    /// A ROS 2 bag (MCAP) read as the bag source reads it.
    Bag,
    /// One ROS 2 image message through the CDR reader.
    Cdr,
}

impl Parser {
    pub const ALL: [Parser; 7] = [
        Parser::Prototxt,
        Parser::Caffemodel,
        Parser::Safetensors,
        Parser::Mapfile,
        Parser::Headers,
        Parser::Bag,
        Parser::Cdr,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Parser::Prototxt => "prototxt",
            Parser::Caffemodel => "caffemodel",
            Parser::Safetensors => "safetensors",
            Parser::Mapfile => "mapfile",
            Parser::Headers => "headers",
            Parser::Bag => "bag",
            Parser::Cdr => "cdr",
        }
    }

    pub fn from_name(s: &str) -> Option<Parser> {
        Parser::ALL.into_iter().find(|p| p.name() == s)
    }
}

/// The bundled definitions, compiled in so the seeds never depend on the working directory.
const BUNDLED: &[&str] = &[
    include_str!("../../models/alexnet/deploy.prototxt"),
    include_str!("../../models/caffenet/deploy.prototxt"),
    include_str!("../../models/googlenet/deploy.prototxt"),
    include_str!("../../models/places205-alexnet/deploy.prototxt"),
    include_str!("../../models/places365-alexnet/deploy.prototxt"),
    include_str!("../../models/places365-googlenet/deploy.prototxt"),
    include_str!("../../models/squeezenet-places365/deploy.prototxt"),
    include_str!("../../models/squeezenet_v1.1/deploy.prototxt"),
];

/// A small network with every layer kind that has weights, in both prototxt dialects' forms.
const SMALL: &str = r#"
name: "small"
input: "data"
input_dim: 1 input_dim: 3 input_dim: 8 input_dim: 8
layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1" convolution_param { num_output: 4 kernel_size: 3 pad: 1 group: 1 } }
layer { name: "conv1/bn" type: "BatchNorm" bottom: "conv1" top: "conv1" batch_norm_param { eps: 0.001 } }
layer { name: "conv1/scale" type: "Scale" bottom: "conv1" top: "conv1" scale_param { bias_term: true } }
layers { name: "relu1" type: RELU bottom: "conv1" top: "conv1" }
layer { name: "pool" type: "Pooling" bottom: "conv1" top: "pool" pooling_param < pool: AVE kernel_h: 3 kernel_w: 2 stride: 2 pad: 1 round_mode: FLOOR > }
layer { name: "norm" type: "LRN" bottom: "pool" top: "norm" lrn_param: { local_size: 3 alpha: 1e-4 beta: 0.75 } }
layer { name: "cat" type: "Concat" bottom: "norm" bottom: "pool" top: "cat" concat_param { axis: 1 } }
layer { name: "fc" type: "InnerProduct" bottom: "cat" top: "fc" inner_product_param { num_output: 5 } }
layer { name: "drop" type: "Dropout" bottom: "fc" top: "fc" include { phase: TEST } }
layer { name: "prob" type: "Softmax" bottom: "fc" top: "prob" }
"#;

const PROTOTXT_TOKENS: &[&[u8]] = &[
    b"{",
    b"}",
    b"<",
    b">",
    b":",
    b"[",
    b"]",
    b",",
    b"\"",
    b"#",
    b"\n",
    b"layer { ",
    b"layers { ",
    b"convolution_param { ",
    b"num_output: ",
    b"kernel_size: ",
    b"stride: ",
    b"pad: ",
    b"group: ",
    b"input_dim: ",
    b"input_shape { dim: ",
    b"dim: ",
    b"global_pooling: true ",
    b"bottom: \"data\" ",
    b"top: \"data\" ",
    b"type: \"Concat\" ",
    b"type: \"InnerProduct\" ",
    b"type: \"Input\" ",
    b"local_size: ",
    b"x: [1, 2, {a: 1}] ",
    b"0x",
    b"e",
    b"\\",
];

fn small_net() -> (NetDef, BlobShapes, Weights) {
    let net = parse_prototxt(SMALL, Path::new("small.prototxt")).expect("the small net parses");
    let shapes = net.blob_shapes().expect("the small net's shapes");
    let weights = Weights::seeded_random(&net, &shapes, 3);
    (net, shapes, weights)
}

/// A parser with its seeds and the state its entry point needs.
pub struct Target {
    pub parser: Parser,
    pub seeds: Vec<Vec<u8>>,
    pub tokens: &'static [&'static [u8]],
    pub max_len: usize,
    net: NetDef,
    shapes: BlobShapes,
    /// The file a `bag` input is written to.
    scratch: Option<crate::ros::Scratch>,
}

impl Target {
    pub fn new(parser: Parser) -> anyhow::Result<Target> {
        let (net, shapes, weights) = small_net();
        let (seeds, tokens, max_len): (Vec<Vec<u8>>, &'static [&'static [u8]], usize) = match parser
        {
            Parser::Prototxt => {
                let mut s: Vec<Vec<u8>> = BUNDLED.iter().map(|t| t.as_bytes().to_vec()).collect();
                s.push(SMALL.as_bytes().to_vec());
                (s, PROTOTXT_TOKENS, 1 << 18)
            }
            Parser::Caffemodel => (caffemodel_seeds(&net, &weights), &[], 1 << 16),
            Parser::Safetensors => (safetensors_seeds(&net, &weights)?, &[], 1 << 16),
            Parser::Mapfile => (mapfile_seeds()?, &[], 1 << 16),
            Parser::Headers => (crate::wire::seeds(), crate::wire::TOKENS, 1 << 12),
            Parser::Bag => (crate::ros::bag_seeds()?, &[], 1 << 16),
            Parser::Cdr => (crate::ros::cdr_seeds(), &[], 1 << 16),
        };
        let scratch = if parser == Parser::Bag { Some(crate::ros::Scratch::new()?) } else { None };
        Ok(Target { parser, seeds, tokens, max_len, net, shapes, scratch })
    }

    /// Runs the parser on `input`. `Err` is a finding: an error that does not name the file.
    pub fn run(&self, input: &[u8]) -> Result<(), String> {
        let file = Path::new(FILE);
        let err = match self.parser {
            Parser::Prototxt => prototxt(input, file),
            Parser::Caffemodel => {
                let a = weights_from_caffemodel(input, file, &self.net, &self.shapes).err();
                let b = mean_from_binaryproto(input, file).err();
                a.or(b).map(|e| e.to_string())
            }
            Parser::Safetensors => Weights::from_safetensors(input, file, &self.net, &self.shapes)
                .err()
                .map(|e| e.to_string()),
            Parser::Mapfile => MapFile::load_bytes(input, file).err().map(|e| e.to_string()),
            Parser::Headers => return crate::wire::run(input),
            Parser::Bag => match &self.scratch {
                Some(s) => crate::ros::bag(input, &s.path),
                None => Some("no scratch file".into()),
            },
            Parser::Cdr => crate::ros::cdr(input),
        };
        match err {
            Some(e) if !e.contains(FILE) => Err(format!("error does not name the file: {e}")),
            _ => Ok(()),
        }
    }
}

/// Parse, infer shapes, resolve taps and, for a definition small enough, make and check
/// seeded weights: what loading an architecture-only model does.
fn prototxt(input: &[u8], file: &Path) -> Option<String> {
    let text = String::from_utf8_lossy(input);
    let net = match parse_prototxt(&text, file) {
        Ok(n) => n,
        Err(e) => return Some(e.to_string()),
    };
    let shapes = match net.blob_shapes() {
        Ok(s) => s,
        Err(e) => return Some(e.in_file(file).to_string()),
    };
    for name in shapes.tap_names().iter().take(64) {
        if let Err(e) = shapes.resolve_tap(&net, name) {
            return Some(format!("tap '{name}' listed but not resolved: {e}"));
        }
    }
    let specs = param_specs(&net, &shapes);
    let values: usize = specs
        .iter()
        .flat_map(|s| &s.blobs)
        .map(|b| b.shape.iter().fold(1usize, |n, &d| n.saturating_mul(d)))
        .fold(0usize, usize::saturating_add);
    if values <= 1 << 16 {
        let w = Weights::seeded_random(&net, &shapes, 1);
        if let Err(e) = w.validate(&net, &shapes, file) {
            return Some(format!("seeded weights do not validate: {e}"));
        }
    }
    None
}

fn caffemodel_seeds(net: &NetDef, weights: &Weights) -> Vec<Vec<u8>> {
    let v2 = encode_caffemodel(net, weights);
    // the same weights as legacy V1 records with 4-D blobs, one of them inside a V0 record
    let blob4 = |t: &dejavu_net::Tensor| {
        let mut d = vec![1i32; 4usize.saturating_sub(t.shape.len())];
        d.extend(t.shape.iter().map(|&x| x as i32));
        pb::BlobProto {
            num: d.first().copied(),
            channels: d.get(1).copied(),
            height: d.get(2).copied(),
            width: d.get(3).copied(),
            double_data: t.data.iter().map(|&v| f64::from(v)).collect(),
            ..Default::default()
        }
    };
    let mut layers = Vec::new();
    for (k, (name, blobs)) in weights.layers.iter().enumerate() {
        let b: Vec<pb::BlobProto> = blobs.iter().map(blob4).collect();
        layers.push(if k == 0 {
            pb::V1LayerParameter {
                layer: Some(pb::V0LayerParameter {
                    name: Some(name.clone()),
                    blobs: b,
                    ..Default::default()
                }),
                ..Default::default()
            }
        } else {
            pb::V1LayerParameter { name: Some(name.clone()), blobs: b, ..Default::default() }
        });
    }
    let v1 =
        pb::NetParameter { name: Some("small".into()), layer: Vec::new(), layers }.encode_to_vec();
    let mean = pb::BlobProto {
        shape: Some(pb::BlobShape { dim: vec![1, 3, 4, 4] }),
        data: (0..48).map(|i| i as f32).collect(),
        ..Default::default()
    }
    .encode_to_vec();
    vec![v2, v1, mean]
}

fn safetensors_seeds(net: &NetDef, weights: &Weights) -> anyhow::Result<Vec<Vec<u8>>> {
    let mut tensors = Vec::new();
    let mut bytes: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for spec in param_specs(net, &net.blob_shapes()?) {
        let Some(blobs) = weights.layer(&spec.layer) else { continue };
        for (b, t) in spec.blobs.iter().zip(blobs) {
            let data: Vec<u8> = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            bytes.push((
                format!("{}.{}", spec.layer.replace('/', "."), b.role),
                t.shape.clone(),
                data,
            ));
        }
    }
    for (name, shape, data) in &bytes {
        tensors.push((
            name.clone(),
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), data)?,
        ));
    }
    let full = safetensors::serialize(tensors.clone(), None)?;
    let one = safetensors::serialize(tensors.into_iter().take(1), None)?;
    Ok(vec![full, one])
}

fn mapfile_seeds() -> anyhow::Result<Vec<Vec<u8>>> {
    let dir = tempfile::tempdir()?;
    let mut seeds = Vec::new();
    for (dim, n) in [(4usize, 3u64), (1, 0), (3, 1)] {
        let path = dir.path().join(format!("seed-{dim}-{n}.map"));
        let spec = MapSpec { model: "squeezenet".into(), layer: "pool5".into(), dim };
        {
            let (mut map, _) = DurableMap::open(&path, &spec, FlushPolicy::Never)?;
            for seq in 0..n {
                let d: Vec<f32> = (0..dim).map(|i| (seq as f32 + 1.0) / (i as f32 + 2.0)).collect();
                map.insert(seq, 1000 + seq, &d)?;
            }
            if n >= 3 {
                // a link entry (version 4) between two of its places
                map.add_links(&[dejavu_index::Link { seq: 2, to: 0 }])?;
            }
        }
        seeds.push(std::fs::read(&path)?);
    }
    Ok(seeds)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_seed_is_accepted() {
        for p in Parser::ALL {
            let t = Target::new(p).expect("target");
            assert!(!t.seeds.is_empty());
            for (k, s) in t.seeds.iter().enumerate() {
                assert_eq!(t.run(s), Ok(()), "{} seed {k}", p.name());
            }
        }
        // the seeds load for real, not only without a crash
        let t = Target::new(Parser::Mapfile).expect("target");
        let (map, _) = MapFile::load_bytes(&t.seeds[0], FILE).expect("seed map");
        assert_eq!((map.len(), map.links().len()), (3, 1));
    }
}
