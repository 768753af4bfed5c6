"""Builds the ONNX graph of a Caffe deploy.prototxt (random weights, Caffe ceil pooling) up to a
tap and prints onnxruntime's median ms/image at batch 1: `peer_onnx.py PROTOTXT TAP THREADS RUNS`.
Used by scripts/bench-vs-peer.sh."""
import re, sys, time, statistics
import numpy as np
import onnx
from onnx import helper, TensorProto, numpy_helper
import onnxruntime as ort


def parse(text):
    """Minimal protobuf text-format reader: returns nested dicts, repeated keys as lists."""
    toks = re.findall(r'"[^"]*"|[{}:]|[^\s{}:"]+', re.sub(r"#.*", "", text))
    pos = 0

    def block():
        nonlocal pos
        d = {}
        while pos < len(toks) and toks[pos] != "}":
            key = toks[pos]; pos += 1
            if toks[pos] == ":":
                pos += 1
            if toks[pos] == "{":
                pos += 1; val = block(); pos += 1
            else:
                val = toks[pos].strip('"'); pos += 1
            d.setdefault(key, []).append(val)
        return d
    return block()


def one(d, k, default=None):
    v = d.get(k)
    return v[0] if v else default


def build(path, tap):
    net = parse(open(path).read())
    layers = net.get("layer") or net.get("layers")
    rng = np.random.default_rng(0)
    nodes, inits, shapes, cur = [], [], {}, {}
    inp = None
    if "input_dim" in net:
        dims = [int(x) for x in net["input_dim"]]
        inp = net["input"][0]; shapes[inp] = dims[1:]
    for L in layers:
        t, name = one(L, "type"), one(L, "name")
        # Caffe blob -> the ONNX value holding its current state: an in-place layer (or a
        # chain of them: relu6 then drop6 on fc6) defines a fresh value each time.
        bots, tops = [cur.get(b, b) for b in L.get("bottom", [])], L.get("top", [])
        top = tops[0]
        out = top if top not in cur else top + "#" + name
        cur[top] = out
        if t == "Input":
            dims = [int(x) for x in L["input_param"][0]["shape"][0]["dim"]]
            inp = top; shapes[top] = dims[1:]
            continue
        b = bots[0] if bots else None
        src = b
        if t == "Convolution":
            p = L["convolution_param"][0]
            n = int(one(p, "num_output")); k = int(one(p, "kernel_size", 1)); s = int(one(p, "stride", 1))
            pad = int(one(p, "pad", 0)); g = int(one(p, "group", 1))
            c, h, w = shapes[src]
            W = rng.standard_normal((n, c // g, k, k), dtype=np.float32) * 0.01
            inits += [numpy_helper.from_array(W, name + "_W"), numpy_helper.from_array(np.zeros(n, np.float32), name + "_b")]
            nodes.append(helper.make_node("Conv", [src, name + "_W", name + "_b"], [out], kernel_shape=[k, k], strides=[s, s], pads=[pad] * 4, group=g))
            shapes[out] = [n, (h + 2 * pad - k) // s + 1, (w + 2 * pad - k) // s + 1]
        elif t == "ReLU":
            nodes.append(helper.make_node("Relu", [src], [out])); shapes[out] = shapes[src]
        elif t == "LRN":
            p = L["lrn_param"][0]
            nodes.append(helper.make_node("LRN", [src], [out], size=int(one(p, "local_size", 5)), alpha=float(one(p, "alpha", 1)), beta=float(one(p, "beta", 0.75)), bias=float(one(p, "k", 1))))
            shapes[out] = shapes[src]
        elif t == "Pooling":
            p = L["pooling_param"][0]
            c, h, w = shapes[src]
            op = "MaxPool" if one(p, "pool", "MAX") == "MAX" else "AveragePool"
            if one(p, "global_pooling") == "true":
                nodes.append(helper.make_node("Global" + op, [src], [out])); shapes[out] = [c, 1, 1]
            else:
                k = int(one(p, "kernel_size")); s = int(one(p, "stride", 1)); pad = int(one(p, "pad", 0))
                kw = dict(kernel_shape=[k, k], strides=[s, s], pads=[pad] * 4, ceil_mode=1)
                if op == "AveragePool":
                    kw["count_include_pad"] = 1
                nodes.append(helper.make_node(op, [src], [out], **kw))
                o = lambda i: -(-(i + 2 * pad - k) // s) + 1
                shapes[out] = [c, o(h), o(w)]
        elif t == "InnerProduct":
            n = int(one(L["inner_product_param"][0], "num_output"))
            d = int(np.prod(shapes[src]))
            W = rng.standard_normal((n, d), dtype=np.float32) * 0.01
            inits += [numpy_helper.from_array(W, name + "_W"), numpy_helper.from_array(np.zeros(n, np.float32), name + "_b")]
            nodes.append(helper.make_node("Flatten", [src], [name + "_flat"]))
            nodes.append(helper.make_node("Gemm", [name + "_flat", name + "_W", name + "_b"], [out], transB=1))
            shapes[out] = [n, 1, 1]
        elif t == "Concat":
            nodes.append(helper.make_node("Concat", bots, [out], axis=1))
            shapes[out] = [sum(shapes[x][0] for x in bots)] + shapes[bots[0]][1:]
        elif t == "Dropout":
            nodes.append(helper.make_node("Identity", [src], [out])); shapes[out] = shapes[src]
        elif t == "Softmax":
            nodes.append(helper.make_node("Softmax", [src], [out], axis=1)); shapes[out] = shapes[src]
        else:
            raise SystemExit(f"{path}: layer type {t} not handled")
        if top == tap or name == tap:
            final = out
            break
    else:
        final = out
    # ONNX rejects '/' and '#' nowhere, but keep outputs simple
    g = helper.make_graph(nodes, "net", [helper.make_tensor_value_info(inp, TensorProto.FLOAT, [1] + shapes[inp])],
                          [helper.make_tensor_value_info(final, TensorProto.FLOAT, None)], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])
    return m, [1] + shapes[inp]


def main():
    path, tap, threads, runs = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    model, ishape = build(path, tap)
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).standard_normal(ishape, dtype=np.float32) * 50
    name = sess.get_inputs()[0].name
    for _ in range(5):
        sess.run(None, {name: x})
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter(); sess.run(None, {name: x}); ts.append((time.perf_counter() - t0) * 1e3)
    print("%.3f" % statistics.median(ts))


main()
