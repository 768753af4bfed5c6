// In-place softmax across channels, one thread per (image, position).

struct Params {
    total: u32, c: u32, hw: u32, off: u32,
    stride: u32, _p0: u32, _p1: u32, _p2: u32,
}

@group(0) @binding(0) var<storage, read_write> x: array<f32>;
@group(0) @binding(1) var<uniform> p: Params;

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wg: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = (wg.y * nwg.x + wg.x) * 256u + lid;
    if (id >= p.total) {
        return;
    }
    let s = id % p.hw;
    let b = id / p.hw;
    let base = b * p.stride + p.off + s;
    var m = -3.402823466e+38;
    for (var c = 0u; c < p.c; c++) {
        m = max(m, x[base + c * p.hw]);
    }
    var sum = 0.0;
    for (var c = 0u; c < p.c; c++) {
        let e = exp(x[base + c * p.hw] - m);
        x[base + c * p.hw] = e;
        sum += e;
    }
    for (var c = 0u; c < p.c; c++) {
        x[base + c * p.hw] = x[base + c * p.hw] / sum;
    }
}
