// Max and average pooling with Caffe's window rules, one thread per output value. The output size
// (ceil or floor rounding) is decided on the host; here the last window is clipped to the input
// (max) or to the padded input (average, whose divisor is the clipped-to-padding window size,
// as in Caffe).

struct Params {
    total: u32, c: u32, h: u32, w: u32,
    oh: u32, ow: u32, kh: u32, kw: u32,
    sh: u32, sw: u32, ph: u32, pw: u32,
    method: u32, in_off: u32, in_stride: u32, out_off: u32,
    out_stride: u32, _p0: u32, _p1: u32, _p2: u32,
    _p3: u32, _p4: u32, _p5: u32, _p6: u32,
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
    let ox = id % p.ow;
    let t = id / p.ow;
    let oy = t % p.oh;
    let t2 = t / p.oh;
    let c = t2 % p.c;
    let b = t2 / p.c;
    let base = b * p.in_stride + p.in_off + c * p.h * p.w;
    var hs = i32(oy * p.sh) - i32(p.ph);
    var ws = i32(ox * p.sw) - i32(p.pw);
    var result = 0.0;
    if (p.method == 0u) {
        let he = min(hs + i32(p.kh), i32(p.h));
        let we = min(ws + i32(p.kw), i32(p.w));
        hs = max(hs, 0);
        ws = max(ws, 0);
        var m = -3.402823466e+38;
        for (var y = hs; y < he; y++) {
            for (var x = ws; x < we; x++) {
                m = max(m, src[base + u32(y) * p.w + u32(x)]);
            }
        }
        result = m;
    } else {
        var he = min(hs + i32(p.kh), i32(p.h + p.ph));
        var we = min(ws + i32(p.kw), i32(p.w + p.pw));
        let size = f32((he - hs) * (we - ws));
        hs = max(hs, 0);
        ws = max(ws, 0);
        he = min(he, i32(p.h));
        we = min(we, i32(p.w));
        var s = 0.0;
        for (var y = hs; y < he; y++) {
            for (var x = ws; x < we; x++) {
                s += src[base + u32(y) * p.w + u32(x)];
            }
        }
        result = s / size;
    }
    let ohw = p.oh * p.ow;
    dst[b * p.out_stride + p.out_off + c * ohw + oy * p.ow + ox] = result;
}
