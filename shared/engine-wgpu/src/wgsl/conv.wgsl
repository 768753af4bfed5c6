// Convolution (and inner product, a convolution whose kernel covers the whole input) as an
// implicit GEMM: C[m, n] = sum_k W[m, k] * X[k, n], where m is an output channel, n an output
// position (image, y, x) across the batch and k an input tap (channel, ky, kx). Input patches are
// gathered on the fly (no im2col buffer). A 256-thread workgroup computes a 64 x 64 tile of C with
// a 4 x 4 register block per thread, staging 16-deep slices of W and X in workgroup memory.
// The epilogue applies per-channel scale/shift (bias, folded batch-norm / scale) and leaky ReLU,
// and writes into a channel-offset view, so a convolution feeding a Concat writes its slice of the
// concat output directly.

struct Params {
    cin: u32, h: u32, w: u32, oh: u32,
    ow: u32, sh: u32, sw: u32, ph: u32,
    pw: u32, m: u32, k: u32, n: u32,
    in_off: u32, in_stride: u32, out_off: u32, out_stride: u32,
    post_off: u32, relu: u32, slope: f32, _p0: u32,
    _p1: u32, _p2: u32, _p3: u32, _p4: u32,
}

// Kernel size as pipeline constants so that the patch-index divisions are by constants.
override KH: u32 = 1u;
override KW: u32 = 1u;

@group(0) @binding(0) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> post: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;
@group(0) @binding(4) var<uniform> p: Params;

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

// [BK][BM / 4] and [BK][BN / 4]
var<workgroup> As: array<vec4<f32>, 256>;
var<workgroup> Bs: array<vec4<f32>, 256>;

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) tid: u32, @builtin(workgroup_id) wg: vec3<u32>) {
    let tx = tid % 16u;
    let ty = tid / 16u;
    let n0 = wg.x * BN;
    let m0 = wg.y * BM;
    let ohw = p.oh * p.ow;
    let hw = p.h * p.w;
    let khw = KH * KW;

    // The X column this thread gathers for every k slice.
    let bn = tid % 64u;
    let bk0 = tid / 64u;
    let gn = n0 + bn;
    let nvalid = gn < p.n;
    var img = 0u;
    var oy = 0u;
    var ox = 0u;
    if (nvalid) {
        img = gn / ohw;
        let s = gn % ohw;
        oy = s / p.ow;
        ox = s % p.ow;
    }
    let iy0 = i32(oy * p.sh) - i32(p.ph);
    let ix0 = i32(ox * p.sw) - i32(p.pw);
    let in_base = img * p.in_stride + p.in_off;

    // The W row slice this thread loads.
    let ak = tid % 16u;
    let am0 = tid / 16u;

    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);

    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        let gk_a = k0 + ak;
        for (var r = 0u; r < 4u; r++) {
            let am = am0 + 16u * r;
            let gm = m0 + am;
            var v = 0.0;
            if (gm < p.m && gk_a < p.k) {
                v = wts[gm * p.k + gk_a];
            }
            As[ak * 16u + am / 4u][am % 4u] = v;
        }
        for (var r = 0u; r < 4u; r++) {
            let bk = bk0 + 4u * r;
            let gk = k0 + bk;
            var v = 0.0;
            if (nvalid && gk < p.k) {
                let ci = gk / khw;
                let rem = gk % khw;
                let iy = iy0 + i32(rem / KW);
                let ix = ix0 + i32(rem % KW);
                if (iy >= 0 && iy < i32(p.h) && ix >= 0 && ix < i32(p.w)) {
                    v = src[in_base + ci * hw + u32(iy) * p.w + u32(ix)];
                }
            }
            Bs[bk * 16u + bn / 4u][bn % 4u] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let a = As[kk * 16u + ty];
            let b = Bs[kk * 16u + tx];
            acc0 += a.x * b;
            acc1 += a.y * b;
            acc2 += a.z * b;
            acc3 += a.w * b;
        }
        workgroupBarrier();
    }

    var acc = array<vec4<f32>, 4>(acc0, acc1, acc2, acc3);
    for (var i = 0u; i < 4u; i++) {
        let gm = m0 + ty * 4u + i;
        if (gm >= p.m) {
            break;
        }
        let pp = post[p.post_off + gm];
        let row = acc[i];
        for (var j = 0u; j < 4u; j++) {
            let g = n0 + tx * 4u + j;
            if (g >= p.n) {
                break;
            }
            var y = row[j] * pp.x + pp.y;
            if (p.relu != 0u && y < 0.0) {
                y = y * p.slope;
            }
            let im = g / ohw;
            let s = g % ohw;
            dst[im * p.out_stride + p.out_off + gm * ohw + s] = y;
        }
    }
}
