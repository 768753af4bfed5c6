//! [`WgpuBackend`]: weights uploaded once, one plan per tap set, one set of buffers and bind
//! groups per (tap set, batch size), and per forward pass only the input upload, one command
//! buffer and the read-back of the tap blobs.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dejavu_engine::{Backend, EngineError};
use dejavu_net::{BlobShapes, LayerKind, Model, Tensor};

use crate::GpuError;
use crate::device::{AdapterChoice, Gpu};
use crate::plan::{self, ConvGeom, Plan};

mod encode;
use encode::{Bind, Encoder};

const WG: u32 = 256;
/// Largest workgroup count along one dispatch dimension that every adapter supports.
const MAX_GROUPS: u32 = 65535;
/// Floats in one kernel parameter block (the largest kernel `Params` struct).
const PARAM_WORDS: usize = 24;
/// Largest batch the matrix-vector inner-product kernel takes (`MAXB` in fc.wgsl), and its
/// output rows per workgroup (`ROWS`).
const FC_MAX_BATCH: usize = 8;
const FC_ROWS: usize = 8;
/// Instances (buffer sets) kept per backend before the cache is emptied.
const MAX_INSTANCES: usize = 8;

/// Timings of the last [`Backend::forward`] call.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GpuTimings {
    /// Images in the call.
    pub batch: usize,
    /// Host wall time of the whole call: input upload, all kernels, read-back, copy-out.
    pub wall: Duration,
    /// Device time from the first kernel's start to the last one's end (summed over
    /// sub-batches), from timestamp queries; `None` where the adapter has none.
    pub device: Option<Duration>,
    /// Device time per layer (sum over sub-batches), in plan order; empty without timestamps.
    pub layers: Vec<(String, Duration)>,
    /// How many sub-batches the call was split into (device binding limits).
    pub sub_batches: usize,
}

/// Chunk of a convolution's weights: output rows `[r0, r0 + rows)` of group `group`.
struct Chunk {
    group: usize,
    r0: usize,
    rows: usize,
    buffer: wgpu::Buffer,
}

struct Kernels {
    conv_module: wgpu::ShaderModule,
    conv: HashMap<(usize, usize), wgpu::ComputePipeline>,
    fc: wgpu::ComputePipeline,
    pool: wgpu::ComputePipeline,
    lrn: wgpu::ComputePipeline,
    eltwise: wgpu::ComputePipeline,
    softmax: wgpu::ComputePipeline,
    copy: wgpu::ComputePipeline,
}

struct Dispatch {
    pipeline: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
    groups: [u32; 3],
}

struct Pass {
    label: String,
    dispatches: Vec<Dispatch>,
}

struct Queries {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    read: wgpu::Buffer,
    count: u32,
}

/// Buffers, bind groups and read-back buffers of one plan at one batch size.
struct Instance {
    buffers: Vec<wgpu::Buffer>,
    input_phys: usize,
    passes: Vec<Pass>,
    /// (physical buffer, bytes, read-back buffer) per tap.
    readbacks: Vec<(usize, u64, wgpu::Buffer)>,
    queries: Option<Queries>,
    // Kept alive for the bind groups.
    _uniforms: wgpu::Buffer,
    _posts: Vec<wgpu::Buffer>,
}

/// The wgpu backend of the engine. Build with [`WgpuBackend::new`] (or
/// [`crate::open_backend`]); see the crate docs for the kernels.
pub struct WgpuBackend {
    gpu: Gpu,
    /// The model without its convolution / inner-product kernels (those live on the device).
    model: Model,
    shapes: BlobShapes,
    kernels: Kernels,
    weights: BTreeMap<String, Vec<Chunk>>,
    plans: HashMap<Vec<String>, Plan>,
    instances: HashMap<(Vec<String>, usize), Instance>,
    last: Option<GpuTimings>,
}

impl WgpuBackend {
    /// Opens an adapter of the given kind and uploads the model's weights.
    pub fn new(model: &Model, choice: AdapterChoice) -> Result<Self, EngineError> {
        let gpu = crate::device::open(choice).map_err(EngineError::from)?;
        Self::with_gpu(gpu, model)
    }

    /// Like [`WgpuBackend::new`], but treats storage bindings as at most `bytes` long (when
    /// below the device's limit), so that the weight-splitting and sub-batch paths can be
    /// exercised on small networks.
    pub fn with_binding_limit(
        model: &Model,
        choice: AdapterChoice,
        bytes: u64,
    ) -> Result<Self, EngineError> {
        let mut gpu = crate::device::open(choice).map_err(EngineError::from)?;
        gpu.limits.max_storage_buffer_binding_size =
            gpu.limits.max_storage_buffer_binding_size.min(bytes);
        Self::with_gpu(gpu, model)
    }

    fn with_gpu(gpu: Gpu, model: &Model) -> Result<Self, EngineError> {
        let shapes = model.net.blob_shapes().map_err(|e| EngineError::Invalid {
            model: model.name.clone(),
            message: e.to_string(),
        })?;
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let kernels = Kernels::new(&gpu.device);
        let mut weights = BTreeMap::new();
        let mut light = model.clone();
        for (i, l) in model.net.layers.iter().enumerate() {
            if !matches!(l.kind, LayerKind::Convolution(_) | LayerKind::InnerProduct(_)) {
                continue;
            }
            let (input, output) = match (
                shapes.layer_inputs.get(i).and_then(|v| v.first()),
                shapes.layer_outputs.get(i).and_then(|v| v.first()),
            ) {
                (Some(&a), Some(&b)) => (a, b),
                _ => return Err(plan::invalid(model, format!("no shapes for layer '{}'", l.name))),
            };
            let (geom, _) = plan::conv_geom(model, i, input, output)?;
            let w = model.weights.layer(&l.name).and_then(|w| w.first()).ok_or_else(|| {
                plan::invalid(model, format!("layer '{}' has no weights", l.name))
            })?;
            let chunks = upload_conv(&gpu, model, &l.name, &geom, w)?;
            weights.insert(l.name.clone(), chunks);
            if let Some(blobs) = light.weights.layers.get_mut(&l.name)
                && let Some(first) = blobs.first_mut()
            {
                *first = Tensor { shape: vec![0], data: Vec::new() };
            }
        }
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuError::Wgpu {
                adapter: gpu.describe(),
                what: "uploading weights and building kernels".into(),
                message: e.to_string(),
            }
            .into());
        }
        Ok(Self {
            gpu,
            model: light,
            shapes,
            kernels,
            weights,
            plans: HashMap::new(),
            instances: HashMap::new(),
            last: None,
        })
    }

    /// Timings of the last successful forward pass.
    pub fn last_timings(&self) -> Option<&GpuTimings> {
        self.last.as_ref()
    }

    /// How many storage buffers hold the weights of convolution / inner-product `layer` (more
    /// than one when they exceed the device's binding limit or the layer is grouped).
    pub fn weight_bindings(&self, layer: &str) -> Option<usize> {
        self.weights.get(layer).map(Vec::len)
    }

    /// Whether the adapter gives device timestamps.
    pub fn has_timestamps(&self) -> bool {
        self.gpu.timestamps
    }

    /// The adapter's storage-binding and buffer limits, for diagnostics.
    pub fn limits(&self) -> &wgpu::Limits {
        &self.gpu.limits
    }

    fn max_binding_bytes(&self) -> u64 {
        max_binding(&self.gpu.limits)
    }

    fn instance(&mut self, key: &[String], batch: usize) -> Result<&Instance, EngineError> {
        let ikey = (key.to_vec(), batch);
        if !self.instances.contains_key(&ikey) {
            if self.instances.len() >= MAX_INSTANCES {
                self.instances.clear();
            }
            let plan = self
                .plans
                .get(key)
                .ok_or_else(|| plan::invalid(&self.model, "plan missing".into()))?;
            let scope = self.gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
            let inst =
                instantiate(&self.gpu, &mut self.kernels, &self.weights, plan, batch, &self.model)?;
            if let Some(e) = pollster::block_on(scope.pop()) {
                return Err(GpuError::Wgpu {
                    adapter: self.gpu.describe(),
                    what: format!("building buffers for batch {batch}"),
                    message: e.to_string(),
                }
                .into());
            }
            self.instances.insert(ikey.clone(), inst);
        }
        self.instances
            .get(&ikey)
            .ok_or_else(|| plan::invalid(&self.model, "instance missing".into()))
    }
}

fn max_binding(l: &wgpu::Limits) -> u64 {
    l.max_storage_buffer_binding_size.min(l.max_buffer_size)
}

fn upload_conv(
    gpu: &Gpu,
    model: &Model,
    layer: &str,
    g: &ConvGeom,
    w: &Tensor,
) -> Result<Vec<Chunk>, EngineError> {
    use wgpu::util::DeviceExt;
    let k = g.k();
    let cout_g = g.output.c / g.group;
    if w.data.len() != g.output.c * k {
        return Err(plan::invalid(
            model,
            format!(
                "layer '{layer}': weights have {} values (shape {:?}), expected {} x {k}",
                w.data.len(),
                w.shape,
                g.output.c
            ),
        ));
    }
    let max_rows = (max_binding(&gpu.limits) / (k as u64 * 4)) as usize;
    if max_rows == 0 {
        return Err(GpuError::Limit {
            adapter: gpu.describe(),
            message: format!("layer '{layer}': one weight row of {k} floats exceeds the storage binding limit of {} bytes", max_binding(&gpu.limits)),
        }
        .into());
    }
    let rows_per = if max_rows >= 64 { max_rows / 64 * 64 } else { max_rows };
    let mut chunks = Vec::new();
    for group in 0..g.group {
        let mut r0 = 0;
        while r0 < cout_g {
            let rows = rows_per.min(cout_g - r0);
            let first = (group * cout_g + r0) * k;
            let data = w.data.get(first..first + rows * k).ok_or_else(|| {
                plan::invalid(model, format!("layer '{layer}': weights too short"))
            })?;
            let buffer = gpu.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(layer),
                contents: bytemuck::cast_slice(data),
                usage: wgpu::BufferUsages::STORAGE,
            });
            chunks.push(Chunk { group, r0, rows, buffer });
            r0 += rows;
        }
    }
    Ok(chunks)
}

impl Kernels {
    fn new(device: &wgpu::Device) -> Self {
        let module = |label: &str, src: &str| {
            device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(src.into()),
            })
        };
        let pipe = |m: &wgpu::ShaderModule, label: &str| pipeline(device, m, label, &[]);
        let conv_module = module("conv", include_str!("wgsl/conv.wgsl"));
        Self {
            fc: pipe(&module("fc", include_str!("wgsl/fc.wgsl")), "fc"),
            pool: pipe(&module("pool", include_str!("wgsl/pool.wgsl")), "pool"),
            lrn: pipe(&module("lrn", include_str!("wgsl/lrn.wgsl")), "lrn"),
            eltwise: pipe(&module("eltwise", include_str!("wgsl/eltwise.wgsl")), "eltwise"),
            softmax: pipe(&module("softmax", include_str!("wgsl/softmax.wgsl")), "softmax"),
            copy: pipe(&module("copy", include_str!("wgsl/copy.wgsl")), "copy"),
            conv_module,
            conv: HashMap::new(),
        }
    }

    fn conv(&mut self, device: &wgpu::Device, kh: usize, kw: usize) -> wgpu::ComputePipeline {
        self.conv
            .entry((kh, kw))
            .or_insert_with(|| {
                pipeline(device, &self.conv_module, "conv", &[("KH", kh as f64), ("KW", kw as f64)])
            })
            .clone()
    }
}

fn pipeline(
    device: &wgpu::Device,
    module: &wgpu::ShaderModule,
    label: &str,
    constants: &[(&str, f64)],
) -> wgpu::ComputePipeline {
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(label),
        layout: None,
        module,
        entry_point: Some("main"),
        compilation_options: wgpu::PipelineCompilationOptions {
            constants,
            zero_initialize_workgroup_memory: false,
        },
        cache: None,
    })
}

fn u(v: usize) -> u32 {
    v as u32
}

/// Workgroup counts for `total` invocations of a 256-wide 1-D kernel (folded into 2-D).
fn groups_1d(total: usize) -> [u32; 3] {
    let wgs = u(total.div_ceil(WG as usize)).max(1);
    let x = wgs.min(MAX_GROUPS);
    [x, wgs.div_ceil(x), 1]
}

/// Buffers, dispatches and bind groups of `plan` at `batch` images.
fn instantiate(
    gpu: &Gpu,
    kernels: &mut Kernels,
    weights: &BTreeMap<String, Vec<Chunk>>,
    plan: &Plan,
    batch: usize,
    model: &Model,
) -> Result<Instance, EngineError> {
    let device = &gpu.device;
    let buffers: Vec<wgpu::Buffer> = plan
        .phys
        .iter()
        .enumerate()
        .map(|(i, &len)| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(&format!("activations {i}")),
                size: (len.max(1) * batch * 4) as u64,
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_DST
                    | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            })
        })
        .collect();
    // Collect dispatches with their parameter blocks and bindings first.
    let mut enc = Encoder::new(gpu, kernels, weights, plan, model, batch);
    for step in &plan.steps {
        enc.step(step)?;
    }
    let mut readbacks = Vec::new();
    for t in &plan.taps {
        let bytes = (t.shape.len() * batch * 4) as u64;
        let rb = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("tap read-back"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        readbacks.push((enc.phys(t)?, bytes, rb));
    }
    let input_phys = enc.phys(&plan.input)?;
    let (passes, uniforms, post_bufs) = bind(gpu, model, &buffers, enc)?;
    let queries = timestamp_queries(gpu, passes.len());
    Ok(Instance {
        buffers,
        input_phys,
        passes,
        readbacks,
        queries,
        _uniforms: uniforms,
        _posts: post_bufs,
    })
}

/// Uploads the encoded dispatches' parameter blocks (one uniform buffer, each block at an
/// aligned offset) and (scale, shift) buffers, and makes their bind groups: one pass per layer,
/// the uniform and (scale, shift) buffers to keep alive.
fn bind(
    gpu: &Gpu,
    model: &Model,
    buffers: &[wgpu::Buffer],
    enc: Encoder<'_>,
) -> Result<(Vec<Pass>, wgpu::Buffer, Vec<wgpu::Buffer>), EngineError> {
    use wgpu::util::DeviceExt;
    let device = &gpu.device;
    let Encoder { pending, posts, conv_chunks, .. } = enc;
    let align = (gpu.limits.min_uniform_buffer_offset_alignment as usize).max(PARAM_WORDS * 4);
    let mut bytes = vec![0u8; align * pending.len().max(1)];
    for (i, p) in pending.iter().enumerate() {
        if let Some(dst) = bytes.get_mut(i * align..i * align + PARAM_WORDS * 4) {
            dst.copy_from_slice(bytemuck::cast_slice(&p.params));
        }
    }
    let uniforms = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("params"),
        contents: &bytes,
        usage: wgpu::BufferUsages::UNIFORM,
    });
    let post_bufs: Vec<wgpu::Buffer> = posts
        .iter()
        .map(|p| {
            let data: &[f32] = bytemuck::cast_slice(p.as_slice());
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("scale-shift"),
                contents: bytemuck::cast_slice(if data.is_empty() {
                    &[0.0f32, 0.0][..]
                } else {
                    data
                }),
                usage: wgpu::BufferUsages::STORAGE,
            })
        })
        .collect();

    let mut passes: Vec<Pass> = Vec::new();
    for (i, p) in pending.into_iter().enumerate() {
        let mut entries = Vec::with_capacity(p.binds.len());
        for (b, bind) in p.binds.iter().enumerate() {
            let resource = match bind {
                Bind::Buf(idx) => buffers
                    .get(*idx)
                    .ok_or_else(|| plan::invalid(model, "buffer index".into()))?
                    .as_entire_binding(),
                Bind::Post(idx) => post_bufs
                    .get(*idx)
                    .ok_or_else(|| plan::invalid(model, "post index".into()))?
                    .as_entire_binding(),
                Bind::Weights(wi, ci) => conv_chunks
                    .get(*wi)
                    .and_then(|c| c.get(*ci))
                    .ok_or_else(|| plan::invalid(model, "weight chunk index".into()))?
                    .buffer
                    .as_entire_binding(),
                Bind::Params => wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &uniforms,
                    offset: (i * align) as u64,
                    size: wgpu::BufferSize::new((PARAM_WORDS * 4) as u64),
                }),
            };
            entries.push(wgpu::BindGroupEntry { binding: b as u32, resource });
        }
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&p.layer),
            layout: &p.pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        let d = Dispatch { pipeline: p.pipeline, bind, groups: p.groups };
        match passes.last_mut() {
            Some(last) if last.label == p.layer => last.dispatches.push(d),
            _ => passes.push(Pass { label: p.layer, dispatches: vec![d] }),
        }
    }
    Ok((passes, uniforms, post_bufs))
}

/// Timestamp queries around each of `passes` passes, where the adapter has them.
fn timestamp_queries(gpu: &Gpu, passes: usize) -> Option<Queries> {
    if !gpu.timestamps || passes == 0 {
        return None;
    }
    let device = &gpu.device;
    let count = u((passes * 2).min(wgpu::QUERY_SET_MAX_QUERIES as usize));
    let set = device.create_query_set(&wgpu::QuerySetDescriptor {
        label: Some("timestamps"),
        ty: wgpu::QueryType::Timestamp,
        count,
    });
    let size = u64::from(count) * 8;
    let resolve = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("timestamps resolve"),
        size,
        usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
        mapped_at_creation: false,
    });
    let read = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("timestamps read"),
        size,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    Some(Queries { set, resolve, read, count })
}

/// Maps `buf` for reading and blocks until done.
fn map_read(gpu: &Gpu, buf: &wgpu::Buffer) -> Result<(), GpuError> {
    let ok = Arc::new(AtomicBool::new(false));
    let flag = ok.clone();
    buf.map_async(wgpu::MapMode::Read, .., move |r| flag.store(r.is_ok(), Ordering::SeqCst));
    gpu.device.poll(wgpu::PollType::Wait { submission_index: None, timeout: None }).map_err(
        |e| GpuError::Wgpu {
            adapter: gpu.describe(),
            what: "waiting for the device".into(),
            message: e.to_string(),
        },
    )?;
    if ok.load(Ordering::SeqCst) {
        Ok(())
    } else {
        Err(GpuError::Wgpu {
            adapter: gpu.describe(),
            what: "mapping a read-back buffer".into(),
            message: "map failed".into(),
        })
    }
}

impl Backend for WgpuBackend {
    fn name(&self) -> String {
        format!("wgpu: {}", self.gpu.describe())
    }

    fn forward(
        &mut self,
        input: &[f32],
        batch: usize,
        taps: &[&str],
    ) -> Result<Vec<Vec<f32>>, EngineError> {
        let start = Instant::now();
        let Some((_, in_shape)) = self.shapes.input() else {
            return Err(plan::invalid(&self.model, "the network declares no input".into()));
        };
        let per = in_shape.len();
        if input.len() != batch * per {
            return Err(EngineError::InputSize {
                model: self.model.name.clone(),
                got: input.len(),
                expected: batch * per,
                batch,
                shape: in_shape.to_string(),
            });
        }
        if let Some(i) = input.iter().position(|v| !v.is_finite()) {
            return Err(plan::invalid(
                &self.model,
                format!("input value {i} is {} (not finite)", input[i]),
            ));
        }
        if taps.is_empty() || batch == 0 {
            return Ok(vec![Vec::new(); taps.len()]);
        }
        let key: Vec<String> = taps.iter().map(|t| (*t).to_owned()).collect();
        if !self.plans.contains_key(&key) {
            let resolved = plan::resolve_taps(&self.model, &self.shapes, taps)?;
            let p = plan::build(&self.model, &self.shapes, &resolved)?;
            self.plans.insert(key.clone(), p);
        }
        let (max_phys, tap_lens) = {
            let p = self
                .plans
                .get(&key)
                .ok_or_else(|| plan::invalid(&self.model, "plan missing".into()))?;
            (
                p.phys.iter().copied().max().unwrap_or(1).max(1),
                p.taps.iter().map(|t| t.shape.len()).collect::<Vec<_>>(),
            )
        };
        let sub = ((self.max_binding_bytes() / (max_phys as u64 * 4)) as usize).min(batch);
        if sub == 0 {
            return Err(GpuError::Limit {
                adapter: self.gpu.describe(),
                message: format!("model {}: one image needs an activation buffer of {} bytes, over the binding limit {}", self.model.name, max_phys * 4, self.max_binding_bytes()),
            }
            .into());
        }
        let mut outs: Vec<Vec<f32>> =
            tap_lens.iter().map(|l| Vec::with_capacity(l * batch)).collect();
        let mut timings = GpuTimings { batch, ..Default::default() };
        let mut device_ns = 0f64;
        let mut layer_ns: Vec<(String, f64)> = Vec::new();
        let period = f64::from(self.gpu.queue.get_timestamp_period());
        let mut b0 = 0;
        while b0 < batch {
            let nb = sub.min(batch - b0);
            timings.sub_batches += 1;
            let describe = self.gpu.describe();
            let scope = self.gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
            self.instance(&key, nb)?;
            let inst = self
                .instances
                .get(&(key.clone(), nb))
                .ok_or_else(|| plan::invalid(&self.model, "instance missing".into()))?;
            let gpu = &self.gpu;
            let chunk = input
                .get(b0 * per..(b0 + nb) * per)
                .ok_or_else(|| plan::invalid(&self.model, "input slice".into()))?;
            let in_buf = inst
                .buffers
                .get(inst.input_phys)
                .ok_or_else(|| plan::invalid(&self.model, "input buffer".into()))?;
            gpu.queue.write_buffer(in_buf, 0, bytemuck::cast_slice(chunk));
            let mut enc = gpu
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("forward") });
            for (pi, pass) in inst.passes.iter().enumerate() {
                let tw =
                    inst.queries.as_ref().filter(|q| (2 * pi + 1) < q.count as usize).map(|q| {
                        wgpu::ComputePassTimestampWrites {
                            query_set: &q.set,
                            beginning_of_pass_write_index: Some(u(2 * pi)),
                            end_of_pass_write_index: Some(u(2 * pi + 1)),
                        }
                    });
                let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(&pass.label),
                    timestamp_writes: tw,
                });
                for d in &pass.dispatches {
                    cp.set_pipeline(&d.pipeline);
                    cp.set_bind_group(0, &d.bind, &[]);
                    cp.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
                }
            }
            for (p, bytes, rb) in &inst.readbacks {
                let src = inst
                    .buffers
                    .get(*p)
                    .ok_or_else(|| plan::invalid(&self.model, "tap buffer".into()))?;
                enc.copy_buffer_to_buffer(src, 0, rb, 0, *bytes);
            }
            if let Some(q) = &inst.queries {
                enc.resolve_query_set(&q.set, 0..q.count, &q.resolve, 0);
                enc.copy_buffer_to_buffer(&q.resolve, 0, &q.read, 0, u64::from(q.count) * 8);
            }
            gpu.queue.submit([enc.finish()]);
            if let Some(e) = pollster::block_on(scope.pop()) {
                return Err(GpuError::Wgpu {
                    adapter: describe,
                    what: "running the forward pass".into(),
                    message: e.to_string(),
                }
                .into());
            }
            for ((_, _, rb), out) in inst.readbacks.iter().zip(outs.iter_mut()) {
                map_read(gpu, rb)?;
                {
                    let view = rb.get_mapped_range(..).map_err(|e| GpuError::Wgpu {
                        adapter: gpu.describe(),
                        what: "reading a tap".into(),
                        message: e.to_string(),
                    })?;
                    out.extend_from_slice(bytemuck::cast_slice::<u8, f32>(&view));
                }
                rb.unmap();
            }
            if let Some(q) = &inst.queries {
                map_read(gpu, &q.read)?;
                {
                    let view = q.read.get_mapped_range(..).map_err(|e| GpuError::Wgpu {
                        adapter: gpu.describe(),
                        what: "reading timestamps".into(),
                        message: e.to_string(),
                    })?;
                    let ts: &[u64] = bytemuck::cast_slice(&view);
                    if let (Some(&first), Some(&last)) =
                        (ts.first(), ts.get(ts.len().saturating_sub(1)))
                    {
                        device_ns += last.saturating_sub(first) as f64 * period;
                    }
                    for (pi, pass) in inst.passes.iter().enumerate() {
                        if let (Some(&a), Some(&b)) = (ts.get(2 * pi), ts.get(2 * pi + 1)) {
                            let ns = b.saturating_sub(a) as f64 * period;
                            match layer_ns.get_mut(pi) {
                                Some(e) => e.1 += ns,
                                None => layer_ns.push((pass.label.clone(), ns)),
                            }
                        }
                    }
                }
                q.read.unmap();
            }
            b0 += nb;
        }
        if self.gpu.timestamps {
            timings.device = Some(Duration::from_secs_f64(device_ns * 1e-9));
            timings.layers = layer_ns
                .into_iter()
                .map(|(l, ns)| (l, Duration::from_secs_f64(ns * 1e-9)))
                .collect();
        }
        timings.wall = start.elapsed();
        self.last = Some(timings);
        Ok(outs)
    }
}
