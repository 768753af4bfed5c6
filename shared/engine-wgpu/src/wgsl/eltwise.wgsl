// In-place per-channel affine y = x * scale[c] + shift[c] (batch-norm, scale) followed by an
// optional leaky ReLU, on a channel-offset view.

struct Params {
    total: u32, c: u32, hw: u32, off: u32,
    stride: u32, relu: u32, slope: f32, _p0: u32,
}

@group(0) @binding(0) var<storage, read_write> x: array<f32>;
@group(0) @binding(1) var<storage, read> post: array<vec2<f32>>;
@group(0) @binding(2) var<uniform> p: Params;

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wg: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = (wg.y * nwg.x + wg.x) * 256u + lid;
    if (id >= p.total) {
        return;
    }
    let s = id % p.hw;
    let t = id / p.hw;
    let c = t % p.c;
    let b = t / p.c;
    let i = b * p.stride + p.off + c * p.hw + s;
    let pp = post[c];
    var y = x[i] * pp.x + pp.y;
    if (p.relu != 0u && y < 0.0) {
        y = y * p.slope;
    }
    x[i] = y;
}
