// Local response normalisation across channels (Caffe): y = x / (k + alpha / n * sum x^2) ^ beta,
// the sum over the channel window [c - (n - 1) / 2, c + n / 2] clipped to the valid channels.

struct Params {
    total: u32, c: u32, hw: u32, size: u32,
    in_off: u32, in_stride: u32, out_off: u32, out_stride: u32,
    alpha_over_n: f32, beta: f32, k: f32, _p0: u32,
}

@group(0) @binding(0) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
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
    let base = b * p.in_stride + p.in_off + s;
    let pre = (p.size - 1u) / 2u;
    let lo = select(0u, c - pre, c >= pre);
    let hi = min(c + (p.size - 1u - pre), p.c - 1u);
    var sum = 0.0;
    for (var j = lo; j <= hi; j++) {
        let v = src[base + j * p.hw];
        sum += v * v;
    }
    let x = src[base + c * p.hw];
    let d = p.k + p.alpha_over_n * max(sum, 0.0);
    dst[b * p.out_stride + p.out_off + c * p.hw + s] = x * pow(d, -p.beta);
}
