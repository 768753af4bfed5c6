//! The projection itself: what it was trained for, its tensors, and `apply`.

use rayon::prelude::*;

use crate::error::{ProjectionError, Result};
use crate::linalg::{self, Threads};

/// How the projection was made.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Principal components of training descriptors, with regularised whitening.
    Pca,
    /// A seeded random matrix with orthonormal rows: needs no training data.
    RandomOrthogonal,
}

impl Kind {
    /// The name stored in the file (`pca`, `random-orthogonal`).
    pub fn name(self) -> &'static str {
        match self {
            Kind::Pca => "pca",
            Kind::RandomOrthogonal => "random-orthogonal",
        }
    }

    /// The kind of a stored name.
    pub fn parse(s: &str) -> Option<Kind> {
        match s {
            "pca" => Some(Kind::Pca),
            "random-orthogonal" => Some(Kind::RandomOrthogonal),
            _ => None,
        }
    }
}

/// What a projection was made for and how: the file's metadata besides its shape and id.
#[derive(Clone, Debug, PartialEq)]
pub struct Meta {
    /// The model whose descriptors it takes (`squeezenet`).
    pub model: String,
    /// The layer (tap) whose descriptors it takes (`pool5`).
    pub layer: String,
    /// How it was made.
    pub kind: Kind,
    /// The training data, in words (folders and image counts), or the seed.
    pub training: String,
    /// Signed square root (then L2 normalisation) of the input before projecting.
    pub input_sqrt: bool,
    /// Signed square root of the output before its L2 normalisation.
    pub output_sqrt: bool,
    /// L2 normalisation of the output (without it, distances between outputs are the
    /// distances between the inputs' projections onto the kept directions).
    pub output_l2: bool,
    /// The whitening rule, in words (`shrinkage 0.1`, `none`).
    pub whitening: String,
}

/// A linear projection from `input_dim` to `output_dim` values:
/// `y = l2(post(scale ⊙ (directions · pre(x) − directions · mean)))`, where `pre` is the
/// optional signed square root (then L2 normalisation) of the input, `post` the optional
/// signed square root of the output and `l2` the (optional, default) L2 normalisation.
#[derive(Clone, Debug)]
pub struct Projection {
    pub(crate) meta: Meta,
    pub(crate) input_dim: usize,
    pub(crate) output_dim: usize,
    /// `input_dim` values subtracted before projecting (zero for a random projection).
    pub(crate) mean: Vec<f32>,
    /// `output_dim x input_dim`, unit rows, row-major.
    pub(crate) directions: Vec<f32>,
    /// Whether `directions` is stored (and was rounded to) IEEE half precision.
    pub(crate) directions_f16: bool,
    /// Per-output weight (the whitening).
    pub(crate) scale: Vec<f32>,
    /// Training variance along each direction (zero for a random projection).
    pub(crate) variance: Vec<f32>,
    /// `directions · mean`.
    pub(crate) offset: Vec<f32>,
    pub(crate) id: String,
}

impl Projection {
    /// The content id: the first 16 hex digits of the SHA-256 of the stored metadata and tensors.
    /// A map or a descriptor stream built with one projection names it by this.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Values in: the layer's descriptor size.
    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    /// Values out: D.
    pub fn out_dim(&self) -> usize {
        self.output_dim
    }

    /// What it was made for and how.
    pub fn meta(&self) -> &Meta {
        &self.meta
    }

    /// The training variance along each output direction, largest first (zeros for a random
    /// projection).
    pub fn variance(&self) -> &[f32] {
        &self.variance
    }

    /// The weight of each output (the whitening).
    pub fn scale(&self) -> &[f32] {
        &self.scale
    }

    /// Refuses a projection made for another model, layer or descriptor size. `used_with`
    /// names where `model` and `layer` come from (a config key, an option).
    pub fn check(&self, model: &str, layer: &str, input_dim: usize, used_with: &str) -> Result<()> {
        let mismatch = |what, trained: String, actual: String| ProjectionError::Mismatch {
            source_name: self.id.clone(),
            what,
            trained,
            actual,
            used_with: used_with.to_string(),
        };
        if self.meta.model != model {
            return Err(mismatch("model", self.meta.model.clone(), model.to_string()));
        }
        if self.meta.layer != layer {
            return Err(mismatch("layer", self.meta.layer.clone(), layer.to_string()));
        }
        if self.input_dim != input_dim {
            return Err(mismatch(
                "input dim",
                self.input_dim.to_string(),
                format!("{input_dim} (the layer's size)"),
            ));
        }
        Ok(())
    }

    fn input_error(&self, found: usize) -> ProjectionError {
        ProjectionError::InputDim { id: self.id.clone(), expected: self.input_dim, found }
    }

    /// Projects one descriptor (`input_dim` values) on the calling thread.
    pub fn apply(&self, x: &[f32]) -> Result<Vec<f32>> {
        let mut out = vec![0.0; self.output_dim];
        self.apply_into(x, &mut out)?;
        Ok(out)
    }

    /// As [`Projection::apply`], into `out` (`out_dim` values); allocates only with
    /// `input_sqrt`.
    pub fn apply_into(&self, x: &[f32], out: &mut [f32]) -> Result<()> {
        if x.len() != self.input_dim {
            return Err(self.input_error(x.len()));
        }
        if out.len() != self.output_dim {
            return Err(ProjectionError::InputDim {
                id: self.id.clone(),
                expected: self.output_dim,
                found: out.len(),
            });
        }
        let pre;
        let x = if self.meta.input_sqrt {
            let mut v = x.to_vec();
            linalg::signed_sqrt(&mut v);
            linalg::l2_normalise(&mut v);
            pre = v;
            &pre[..]
        } else {
            x
        };
        linalg::mul_abt(x, &self.directions, out, 1, self.output_dim, self.input_dim, Threads::One);
        self.finish_row(out);
        Ok(())
    }

    /// Projects `x.len() / input_dim` descriptors (row-major) with the rayon pool; returns the
    /// rows' `out_dim` values, row-major.
    pub fn apply_batch(&self, x: &[f32]) -> Result<Vec<f32>> {
        if self.input_dim == 0 || !x.len().is_multiple_of(self.input_dim) {
            return Err(self.input_error(x.len()));
        }
        let rows = x.len() / self.input_dim;
        let mut out = vec![0.0; rows * self.output_dim];
        // Blocks of rows keep the signed-square-root copy small.
        const BLOCK: usize = 256;
        for (xb, ob) in
            x.chunks(BLOCK * self.input_dim).zip(out.chunks_mut(BLOCK * self.output_dim))
        {
            let n = xb.len() / self.input_dim;
            let pre;
            let xb = if self.meta.input_sqrt {
                let mut v = xb.to_vec();
                v.par_chunks_mut(self.input_dim).for_each(|r| {
                    linalg::signed_sqrt(r);
                    linalg::l2_normalise(r);
                });
                pre = v;
                &pre[..]
            } else {
                xb
            };
            linalg::mul_abt(
                xb,
                &self.directions,
                ob,
                n,
                self.output_dim,
                self.input_dim,
                Threads::Pool,
            );
            ob.par_chunks_mut(self.output_dim).for_each(|r| self.finish_row(r));
        }
        Ok(out)
    }

    /// Centres, weights and normalises one projected row in place.
    fn finish_row(&self, row: &mut [f32]) {
        for ((y, o), s) in row.iter_mut().zip(&self.offset).zip(&self.scale) {
            *y = (*y - o) * s;
        }
        if self.meta.output_sqrt {
            linalg::signed_sqrt(row);
        }
        if self.meta.output_l2 {
            linalg::l2_normalise(row);
        }
    }

    /// Builds a projection from its parts, checking shapes and values, rounding `directions` to
    /// half precision when `f16`, and computing its id. `path` names the source in errors.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_parts(
        meta: Meta,
        input_dim: usize,
        output_dim: usize,
        mean: Vec<f32>,
        mut directions: Vec<f32>,
        f16: bool,
        scale: Vec<f32>,
        variance: Vec<f32>,
        path: &std::path::Path,
    ) -> Result<Projection> {
        let tensor = |tensor, message: String| ProjectionError::Tensor {
            path: path.to_path_buf(),
            tensor,
            message,
        };
        if output_dim == 0 || input_dim == 0 || output_dim > input_dim {
            return Err(ProjectionError::Metadata {
                path: path.to_path_buf(),
                key: "output_dim",
                message: format!(
                    "{output_dim} outputs from {input_dim} inputs: need 1 <= output_dim <= input_dim"
                ),
            });
        }
        for (name, t, want) in [
            ("mean", &mean, input_dim),
            ("directions", &directions, input_dim * output_dim),
            ("scale", &scale, output_dim),
            ("variance", &variance, output_dim),
        ] {
            if t.len() != want {
                return Err(tensor(name, format!("{} values, expected {want}", t.len())));
            }
            if let Some((index, value)) = t.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(ProjectionError::NonFinite {
                    path: path.to_path_buf(),
                    tensor: name,
                    index,
                    value: *value,
                });
            }
        }
        if f16 {
            directions.iter_mut().for_each(|v| *v = half::f16::from_f32(*v).to_f32());
        }
        let mut offset = vec![0.0; output_dim];
        linalg::mul_abt(&mean, &directions, &mut offset, 1, output_dim, input_dim, Threads::Pool);
        let mut p = Projection {
            meta,
            input_dim,
            output_dim,
            mean,
            directions,
            directions_f16: f16,
            scale,
            variance,
            offset,
            id: String::new(),
        };
        p.id = crate::file::content_id(&p);
        Ok(p)
    }
}
