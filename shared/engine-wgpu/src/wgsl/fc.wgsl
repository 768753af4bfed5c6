// Inner product at small batch (a matrix-vector product per image): 32 threads per output row
// read the row's weights once, coalesced, for up to MAXB images, and reduce in workgroup memory.
// At batch 1 the GEMM tile of conv.wgsl would leave 63 of its 64 columns idle.

struct Params {
    k: u32, m: u32, batch: u32, in_off: u32,
    in_stride: u32, out_off: u32, out_stride: u32, post_off: u32,
    relu: u32, slope: f32, _p0: u32, _p1: u32,
}

@group(0) @binding(0) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> post: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;
@group(0) @binding(4) var<uniform> p: Params;

const ROWS: u32 = 8u;
const MAXB: u32 = 8u;

var<workgroup> red: array<f32, 2048>; // 256 threads x MAXB

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wg: vec3<u32>) {
    let r = lid / 32u;
    let lane = lid % 32u;
    let gm = wg.x * ROWS + r;
    var acc = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    if (gm < p.m) {
        let row = gm * p.k;
        for (var k = lane; k < p.k; k += 32u) {
            let w = wts[row + k];
            for (var b = 0u; b < p.batch; b++) {
                acc[b] += w * src[b * p.in_stride + p.in_off + k];
            }
        }
    }
    for (var b = 0u; b < MAXB; b++) {
        red[lid * MAXB + b] = acc[b];
    }
    workgroupBarrier();
    for (var s = 16u; s > 0u; s = s / 2u) {
        if (lane < s) {
            for (var b = 0u; b < MAXB; b++) {
                red[lid * MAXB + b] += red[(lid + s) * MAXB + b];
            }
        }
        workgroupBarrier();
    }
    if (gm < p.m && lane < p.batch) {
        let pp = post[p.post_off + gm];
        var y = red[(r * 32u) * MAXB + lane] * pp.x + pp.y;
        if (p.relu != 0u && y < 0.0) {
            y = y * p.slope;
        }
        dst[lane * p.out_stride + p.out_off + gm] = y;
    }
}
