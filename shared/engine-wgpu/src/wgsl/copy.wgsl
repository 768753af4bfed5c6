// Copies a view (channel offset and image stride) into another view: concat inputs that could
// not be written in place, out-of-place element-wise layers, tap capture.

struct Params {
    total: u32, len: u32, in_off: u32, in_stride: u32,
    out_off: u32, out_stride: u32, _p0: u32, _p1: u32,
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
    let i = id % p.len;
    let b = id / p.len;
    dst[b * p.out_stride + p.out_off + i] = src[b * p.in_stride + p.in_off + i];
}
