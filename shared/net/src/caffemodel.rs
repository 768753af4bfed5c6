//! Binary `.caffemodel` weights: Caffe's `NetParameter` protobuf, decoded with prost from our
//! own subset of caffe.proto (`proto/caffe.proto`, compiled by protox in build.rs). Both V2
//! `layer` records and legacy V1 `layers` (and V0 inside them) are read; blobs are matched to
//! the network definition by layer name and checked blob by blob.
//!
//! Hostile input is bounded (`docs/LIMITS.md`): files of at most [`MAX_WEIGHTS_BYTES`] (mean
//! images [`MAX_MEAN_BYTES`]), message nesting at most prost's recursion limit (100), and every
//! tensor's size comes from the network definition, never from the file.

use std::collections::BTreeMap;
use std::path::Path;

use prost::Message;

use crate::error::NetError;
use crate::graph::NetDef;
use crate::limits::{MAX_MEAN_BYTES, MAX_WEIGHTS_BYTES, read_capped};
use crate::shapes::BlobShapes;
use crate::weights::{Tensor, Weights, param_specs, same_shape};

/// Generated protobuf types (see `proto/caffe.proto`).
#[allow(clippy::all, missing_docs)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/caffe.rs"));
}

fn blob_shape(b: &pb::BlobProto) -> Vec<usize> {
    match &b.shape {
        Some(s) => s.dim.iter().map(|&d| usize::try_from(d).unwrap_or(0)).collect(),
        None => [b.num(), b.channels(), b.height(), b.width()]
            .iter()
            .map(|&d| usize::try_from(d).unwrap_or(0))
            .collect(),
    }
}

fn blob_data(b: &pb::BlobProto) -> Vec<f32> {
    if b.data.is_empty() {
        b.double_data.iter().map(|&d| d as f32).collect()
    } else {
        b.data.clone()
    }
}

/// Every layer's blobs in a decoded NetParameter, by layer name (V2, then V1/V0 records).
fn layer_blobs(net: &pb::NetParameter) -> BTreeMap<&str, &[pb::BlobProto]> {
    let mut out = BTreeMap::new();
    for l in &net.layer {
        if !l.blobs.is_empty() {
            out.insert(l.name(), l.blobs.as_slice());
        }
    }
    for l in &net.layers {
        if !l.blobs.is_empty() {
            out.insert(l.name(), l.blobs.as_slice());
        } else if let Some(v0) = &l.layer
            && !v0.blobs.is_empty()
        {
            out.insert(v0.name(), v0.blobs.as_slice());
        }
    }
    out
}

/// Read a `.caffemodel` and take from it every blob `net` needs.
pub fn load_caffemodel(path: &Path, net: &NetDef) -> Result<Weights, NetError> {
    let bytes = read_capped(path, MAX_WEIGHTS_BYTES, "caffemodel")?;
    let shapes = net.blob_shapes().map_err(|e| e.in_file(path))?;
    weights_from_caffemodel(&bytes, path, net, &shapes)
}

/// Decode `.caffemodel` bytes against `net`; `file` names the source in errors. A layer of the
/// definition with learned parameters but no record in the file, a wrong number of blobs or a
/// blob of the wrong shape is an error.
pub fn weights_from_caffemodel(
    bytes: &[u8],
    file: &Path,
    net: &NetDef,
    shapes: &BlobShapes,
) -> Result<Weights, NetError> {
    if bytes.len() as u64 > MAX_WEIGHTS_BYTES {
        return Err(NetError::TooLarge {
            file: file.to_owned(),
            what: "caffemodel".into(),
            size: bytes.len() as u64,
            limit: MAX_WEIGHTS_BYTES,
        });
    }
    let decoded = pb::NetParameter::decode(bytes).map_err(|e| NetError::WeightsFormat {
        file: file.to_owned(),
        format: "caffemodel (Caffe NetParameter protobuf)",
        problem: e.to_string(),
    })?;
    let by_name = layer_blobs(&decoded);
    if by_name.is_empty() {
        return Err(NetError::WeightsFormat {
            file: file.to_owned(),
            format: "caffemodel (Caffe NetParameter protobuf)",
            problem: "no layer carries any weight blob".into(),
        });
    }
    let mut weights = Weights::default();
    for spec in param_specs(net, shapes) {
        let Some(blobs) = by_name.get(spec.layer.as_str()) else {
            return Err(NetError::MissingLayer {
                file: file.to_owned(),
                layer: spec.layer,
                kind: spec.kind,
            });
        };
        if blobs.len() != spec.blobs.len() {
            return Err(NetError::BlobCount {
                file: file.to_owned(),
                layer: spec.layer,
                expected: spec.blobs.len(),
                found: blobs.len(),
            });
        }
        let mut out = Vec::with_capacity(blobs.len());
        for (i, (b, s)) in blobs.iter().zip(&spec.blobs).enumerate() {
            let tensor = format!("{} blob {i} ({})", spec.layer, s.role);
            let found = blob_shape(b);
            if !same_shape(&found, &s.shape) {
                return Err(NetError::TensorShape {
                    file: file.to_owned(),
                    tensor,
                    expected: s.shape.clone(),
                    found,
                });
            }
            let data = blob_data(b);
            let numel: usize = s.shape.iter().product();
            if data.len() != numel {
                return Err(NetError::Tensor {
                    file: file.to_owned(),
                    tensor,
                    problem: format!(
                        "holds {} values, its shape {:?} needs {numel}",
                        data.len(),
                        s.shape
                    ),
                });
            }
            if let Some(k) = data.iter().position(|v| !v.is_finite()) {
                return Err(NetError::Tensor {
                    file: file.to_owned(),
                    tensor,
                    problem: format!("value at index {k} is not finite"),
                });
            }
            out.push(Tensor { shape: s.shape.clone(), data });
        }
        weights.layers.insert(spec.layer, out);
    }
    Ok(weights)
}

/// Encode weights as a V2 `.caffemodel` (layer records with name, type and blobs), in the
/// network's layer order. Used by tests and by tools that export weights.
pub fn encode_caffemodel(net: &NetDef, weights: &Weights) -> Vec<u8> {
    let layer = net
        .layers
        .iter()
        .filter_map(|l| {
            let blobs = weights.layer(&l.name)?;
            Some(pb::LayerParameter {
                name: Some(l.name.clone()),
                r#type: Some(l.kind.type_name().to_owned()),
                blobs: blobs
                    .iter()
                    .map(|t| pb::BlobProto {
                        shape: Some(pb::BlobShape {
                            dim: t.shape.iter().map(|&d| d as i64).collect(),
                        }),
                        data: t.data.clone(),
                        ..Default::default()
                    })
                    .collect(),
            })
        })
        .collect();
    pb::NetParameter { name: Some(net.name.clone()), layer, layers: Vec::new() }.encode_to_vec()
}

/// Per-channel mean of a Caffe mean image (`*.binaryproto`, a BlobProto `1 x C x H x W`), in
/// the file's channel order (B, G, R for Caffe models).
pub fn read_mean_binaryproto(path: &Path) -> Result<Vec<f32>, NetError> {
    let bytes = read_capped(path, MAX_MEAN_BYTES, "mean image (binaryproto)")?;
    mean_from_binaryproto(&bytes, path)
}

/// Per-channel mean of mean-image bytes (see [`read_mean_binaryproto`]); `file` names the
/// source in errors.
pub fn mean_from_binaryproto(bytes: &[u8], file: &Path) -> Result<Vec<f32>, NetError> {
    if bytes.len() as u64 > MAX_MEAN_BYTES {
        return Err(NetError::TooLarge {
            file: file.to_owned(),
            what: "mean image (binaryproto)".into(),
            size: bytes.len() as u64,
            limit: MAX_MEAN_BYTES,
        });
    }
    let blob = pb::BlobProto::decode(bytes).map_err(|e| NetError::WeightsFormat {
        file: file.to_owned(),
        format: "binaryproto (Caffe BlobProto)",
        problem: e.to_string(),
    })?;
    let shape = blob_shape(&blob);
    let data = blob_data(&blob);
    let fits = |c: usize, h: usize, w: usize| {
        let plane = h.checked_mul(w).filter(|&p| p > 0)?;
        (c > 0 && plane.checked_mul(c) == Some(data.len())).then_some((c, plane))
    };
    let found = match shape.as_slice() {
        [_, c, h, w] | [c, h, w] => fits(*c, *h, *w),
        _ => None,
    };
    let Some((c, plane)) = found else {
        return Err(NetError::WeightsFormat {
            file: file.to_owned(),
            format: "binaryproto (Caffe BlobProto)",
            problem: format!("shape {shape:?} does not fit {} values as C x H x W", data.len()),
        });
    };
    Ok(data
        .chunks(plane)
        .take(c)
        .map(|p| (p.iter().map(|&v| f64::from(v)).sum::<f64>() / plane as f64) as f32)
        .collect())
}
