#!/usr/bin/env python3
"""ALIKED's graph with a head that reads its four scales at the keypoints.

The ALIKED graphs of ../shared/models-aliked compute what the reference code does: the
four scales of the backbone, each projected to D/4 channels (x1 at full resolution, x2 at
1/2, x3 at 1/8, x4 at 1/32), are upsampled bilinearly to full resolution and concatenated
into a D-channel map; the score head runs on it, and the map, L2-normalised per pixel, is
what the descriptor head (SDDH) reads at each keypoint's 3x3 patch and at its 16 learned
offsets. That full-resolution D-channel map is most of the graph's time (1024x704, 2
threads: its norm, division, concatenation, upsampling and the sampling of it take 1.3 s of
aliked-n16's 2.1 s).

This script rewrites the graph without it, computing the same values in another order:
- the score head's first layer is a 1x1 convolution, linear per pixel, and bilinear
  upsampling is linear per channel, so the two commute: each scale is projected to the
  head's 8 channels first and only those are upsampled and summed;
- the descriptor head reads the map at integer pixels (the patches) and at bilinear
  samples between them (the offsets). A pixel's D channels are gathered from the four
  scales at that pixel (the coarse ones interpolated exactly as the upsampling does,
  align_corners) and normalised there; a bilinear sample is the weighted sum of its four
  corner pixels so computed, corners outside the image reading zero (grid_sample's zero
  padding).
Everything else (the backbone, the score head's other layers, non-maximum suppression,
the top-K, the soft-argmax, the rest of SDDH) is the original graph, node for node, but
that the soft-argmax and SDDH run only for the top-K keypoints whose score is above
ALIKED's detection threshold (0.2), the only ones the toolkit keeps: the outputs have a
row per such keypoint (at least one), in the source's rank order, instead of K rows.
The inputs and the outputs' meaning are unchanged.

    .venv/bin/python scripts/aliked_sparse_head.py --models ../shared/models-aliked --out DIR [--image PHOTO]

writes DIR/models.toml: the source manifest's entries (files referenced by a path relative
to DIR, hashes unchanged) and, per ALIKED entry, `NAME-sparse` with its rewritten graph,
`derived_from` its source and a `rewrite` record: the parity figures measured on PHOTO
(default: MODELS/reference/input.png) by running both graphs, the share of the source's
keypoints found within 0.01 px, the descriptor cosines, and the seconds of each (2
threads). A rewrite that finds under 99.9 % of them, or whose 1st-percentile cosine is
under 0.9999, is not written. The toolkit uses a rewrite in its source's stead (maps of
either accept queries of the other). Needs only numpy, onnx, onnxruntime, Pillow and
tomli-w (.venv; no torch).
"""

import argparse
import hashlib
import json
import os
import sys
import time
import tomllib
from pathlib import Path

try:
    import numpy as np
    import onnx
    import tomli_w
    from onnx import helper, numpy_helper, TensorProto
except ImportError as e:  # a set-up problem, said plainly
    sys.exit(f"aliked_sparse_head: {e}. Run scripts/setup.sh (it installs scripts/requirements.txt into .venv) and use .venv/bin/python")


# ALIKED's detection threshold: the decoder keeps the keypoints scored above it
# (DETECTION_THRESHOLD in shared/src/features/aliked.rs).
DETECTION_THRESHOLD = 0.2


class RewriteError(Exception):
    pass


class Graph:
    """The source graph's nodes with their producers and consumers, and new nodes added."""

    def __init__(self, model):
        self.model = model
        self.g = model.graph
        self.inits = {i.name: i for i in self.g.initializer}
        self.producer = {o: n for n in self.g.node for o in n.output}
        self.consumers = {}
        for n in self.g.node:
            for i in n.input:
                self.consumers.setdefault(i, []).append(n)
        self.new_nodes = []
        self.new_inits = []
        self.count = 0

    def fresh(self, tag):
        self.count += 1
        return f"sparse_head_{tag}_{self.count}"

    def const(self, value, dtype=np.float32, tag="c"):
        name = self.fresh(tag)
        self.new_inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type, inputs, tag=None, outputs=None, **attrs):
        outs = outputs or [self.fresh(tag or op_type.lower())]
        self.new_nodes.append(helper.make_node(op_type, inputs, outs, name=self.fresh("node"), **attrs))
        return outs[0]

    def init_array(self, name):
        if name not in self.inits:
            raise RewriteError(f"'{name}' is not a constant of the graph")
        return numpy_helper.to_array(self.inits[name])

    def only(self, nodes, what):
        if len(nodes) != 1:
            raise RewriteError(f"expected one {what}, found {len(nodes)}: is this an ALIKED graph from export_aliked.py?")
        return nodes[0]


def rewrite(model):
    gr = Graph(model)
    g = gr.g
    # The concatenation of the four scales: x1 and three Resize (upsampling) outputs.
    cat = gr.only([n for n in g.node if n.op_type == "Concat" and len(n.input) == 4
                   and sum(gr.producer.get(i) is not None and gr.producer[i].op_type == "Resize" for i in n.input) == 3],
                  "concatenation of four scales")
    x1 = cat.input[0]
    resizes = [gr.producer[i] for i in cat.input[1:]]
    scales = [x for x in (r.input[0] for r in resizes)]
    factors = []
    for r in resizes:
        s = gr.init_array(r.input[2])
        if list(s[:2]) != [1, 1] or s[2] != s[3]:
            raise RewriteError(f"upsampling {r.name} has scales {s}")
        factors.append(float(s[2]))
    users = gr.consumers[cat.output[0]]
    score_conv = gr.only([n for n in users if n.op_type == "Conv"], "score-head convolution on the concatenation")
    div = gr.only([n for n in users if n.op_type == "Div"], "normalisation of the concatenation")
    feature_map = div.output[0]
    sampler = gr.only([n for n in gr.consumers[feature_map] if n.op_type == "GridSample"], "sampling of the feature map")
    # The patches: Reshape(map, [D, H*W]) -> Transpose -> GatherND(rows, indices [P, 1]).
    reshape = gr.only([n for n in gr.consumers[feature_map] if n.op_type == "Reshape"], "reshape of the feature map")
    transpose = gr.only(gr.consumers[reshape.output[0]], "transpose of the reshaped map")
    gather = gr.only(gr.consumers[transpose.output[0]], "gather of the patches")
    if transpose.op_type != "Transpose" or gather.op_type != "GatherND":
        raise RewriteError(f"the patches are read by {transpose.op_type} -> {gather.op_type}, not Transpose -> GatherND")

    weight = gr.init_array(score_conv.input[1])          # [8, D, 1, 1]
    bias = score_conv.input[2] if len(score_conv.input) > 2 and score_conv.input[2] else None
    d = weight.shape[1]
    quarter = d // 4
    image = g.input[0].name

    # --- the score head's first layer, per scale, then upsampled and summed.
    terms = []
    for k, x in enumerate([x1] + scales):
        w = gr.const(weight[:, k * quarter:(k + 1) * quarter], tag="score_w")
        inputs = [x, w] + ([bias] if bias and k == 0 else [])
        y = gr.op("Conv", inputs, tag="score_part", kernel_shape=[1, 1])
        if k > 0:
            r = resizes[k - 1]
            attrs = {a.name: helper.get_attribute_value(a) for a in r.attribute}
            y = gr.op("Resize", [y, "", r.input[2]], tag="score_up", **attrs)
        terms.append(y)
    gr.op("Sum", terms, outputs=[score_conv.output[0]])

    # --- sizes: the full-resolution H, W and each scale's h, w (int64 scalars and floats).
    def dims(x):
        s = gr.op("Shape", [x], tag="shape")
        h = gr.op("Gather", [s, gr.const(2, np.int64)], tag="h", axis=0)
        w = gr.op("Gather", [s, gr.const(3, np.int64)], tag="w", axis=0)
        return h, w

    full_h, full_w = dims(image)
    as_float = lambda v: gr.op("Cast", [v], tag="f", to=TensorProto.FLOAT)
    one_i, one_f, zero_f = gr.const(1, np.int64), gr.const(1.0), gr.const(0.0)
    full_w_last = gr.op("Sub", [full_w, one_i], tag="w1")
    full_h_last = gr.op("Sub", [full_h, one_i], tag="h1")

    # Each scale as a table of rows: [h*w, D/4], so that a pixel's channels are one row.
    tables = []
    for x in [x1] + scales:
        h, w = dims(x)
        flat = gr.op("Reshape", [x, gr.const([quarter, -1], np.int64)], tag="flat")
        table = gr.op("Transpose", [flat], tag="table", perm=[1, 0])
        tables.append((table, h, w))

    def column(v):  # [P] -> [P, 1]
        return gr.op("Unsqueeze", [v, gr.const([1], np.int64)], tag="col")

    def stack(vs):  # k tensors [P] -> [P, k]
        return gr.op("Concat", [column(v) for v in vs], tag="stack", axis=1)

    def weighted_rows(table, index, weight, channels):
        """sum_j weight[p, j] table[index[p, j]] for [P, k] index and weight: [P, channels]."""
        taps = gr.op("Gather", [table, index], tag="taps", axis=0)                       # [P, k, C]
        w = gr.op("Unsqueeze", [weight, gr.const([1], np.int64)], tag="tap_w")           # [P, 1, k]
        return gr.op("Reshape", [gr.op("MatMul", [w, taps]), gr.const([-1, channels], np.int64)], tag="mixed")

    def taps_along(v, n, full_last):
        """Where full-resolution coordinate v ([P] float) falls on a scale of n pixels
        (align_corners): the two neighbours and the fraction towards the second."""
        s = gr.op("Mul", [v, gr.op("Div", [as_float(gr.op("Sub", [n, one_i])), as_float(full_last)])])
        f = gr.op("Floor", [s])
        lo = gr.op("Cast", [f], to=TensorProto.INT64)
        hi = gr.op("Min", [gr.op("Add", [lo, one_i]), gr.op("Sub", [n, one_i])])
        return lo, hi, gr.op("Sub", [s, f])

    def bilinear_weights(ax, ay):
        bx, by = gr.op("Sub", [one_f, ax]), gr.op("Sub", [one_f, ay])
        return [gr.op("Mul", [bx, by]), gr.op("Mul", [ax, by]), gr.op("Mul", [bx, ay]), gr.op("Mul", [ax, ay])]

    def features_at_pixels(xi, yi):
        """The normalised D channels at integer pixels (xi, yi) ([P] int64): [P, D]."""
        table, _, _ = tables[0]
        parts = [gr.op("Gather", [table, gr.op("Add", [gr.op("Mul", [yi, full_w]), xi])], tag="rows", axis=0)]
        xf, yf = as_float(xi), as_float(yi)
        for table, h, w in tables[1:]:
            x0, x1_, ax = taps_along(xf, w, full_w_last)
            y0, y1_, ay = taps_along(yf, h, full_h_last)
            at = lambda y, x: gr.op("Add", [gr.op("Mul", [y, w]), x])
            index = stack([at(y0, x0), at(y0, x1_), at(y1_, x0), at(y1_, x1_)])
            parts.append(weighted_rows(table, index, stack(bilinear_weights(ax, ay)), quarter))
        f = gr.op("Concat", parts, tag="pixel", axis=1)
        norm = gr.op("ReduceL2", [f, gr.const([1], np.int64)], tag="norm", keepdims=1)
        return gr.op("Div", [f, gr.op("Max", [norm, gr.const(1e-12)])], tag="normed")

    # --- the patches: pixel indices y * W + x.
    index = gr.op("Squeeze", [gather.input[1], gr.const([1], np.int64)], tag="index")
    patch_y = gr.op("Div", [index, full_w], tag="py")
    patch_x = gr.op("Sub", [index, gr.op("Mul", [patch_y, full_w])], tag="px")
    gr.op("Identity", [features_at_pixels(patch_x, patch_y)], outputs=[gather.output[0]])

    # --- the bilinear samples: grid [1, Q, 1, 2] in [-1, 1], align_corners.
    grid = gr.op("Reshape", [sampler.input[1], gr.const([-1, 2], np.int64)], tag="grid")
    gx = gr.op("Gather", [grid, gr.const(0, np.int64)], axis=1)
    gy = gr.op("Gather", [grid, gr.const(1, np.int64)], axis=1)
    half = gr.const(0.5)
    px = gr.op("Mul", [gr.op("Mul", [gr.op("Add", [gx, one_f]), half]), as_float(full_w_last)])
    py = gr.op("Mul", [gr.op("Mul", [gr.op("Add", [gy, one_f]), half]), as_float(full_h_last)])
    fx, fy = gr.op("Floor", [px]), gr.op("Floor", [py])
    ax, ay = gr.op("Sub", [px, fx]), gr.op("Sub", [py, fy])
    x0, y0 = gr.op("Cast", [fx], to=TensorProto.INT64), gr.op("Cast", [fy], to=TensorProto.INT64)
    corners_x, corners_y, weights = [], [], []
    zero_i = gr.const(0, np.int64)
    for (dx, dy), wgt in zip(((0, 0), (1, 0), (0, 1), (1, 1)), bilinear_weights(ax, ay)):
        cx = gr.op("Add", [x0, gr.const(dx, np.int64)]) if dx else x0
        cy = gr.op("Add", [y0, gr.const(dy, np.int64)]) if dy else y0
        inside = gr.op("And", [gr.op("And", [gr.op("GreaterOrEqual", [cx, zero_i]), gr.op("LessOrEqual", [cx, full_w_last])]),
                               gr.op("And", [gr.op("GreaterOrEqual", [cy, zero_i]), gr.op("LessOrEqual", [cy, full_h_last])])])
        corners_x.append(gr.op("Min", [gr.op("Max", [cx, zero_i]), full_w_last]))
        corners_y.append(gr.op("Min", [gr.op("Max", [cy, zero_i]), full_h_last]))
        weights.append(gr.op("Where", [inside, wgt, zero_f]))
    # The four corners of every sample as consecutive pixels: [Q * 4].
    flat = lambda vs: gr.op("Reshape", [stack(vs), gr.const([-1], np.int64)], tag="corners")
    corner_features = features_at_pixels(flat(corners_x), flat(corners_y))                  # [4Q, D]
    corner_features = gr.op("Reshape", [corner_features, gr.const([-1, 4, d], np.int64)])   # [Q, 4, D]
    w = gr.op("Unsqueeze", [stack(weights), gr.const([1], np.int64)])                       # [Q, 1, 4]
    sampled = gr.op("Reshape", [gr.op("MatMul", [w, corner_features]), gr.const([-1, d], np.int64)])  # [Q, D]
    # As grid_sample gives it: [1, D, Q, 1].
    sampled = gr.op("Transpose", [sampled], perm=[1, 0])
    gr.op("Unsqueeze", [sampled, gr.const([0, 3], np.int64)], outputs=[sampler.output[0]])

    replaced = {score_conv.name, sampler.name, gather.name}
    kept = [n for n in g.node if n.name not in replaced]
    del g.node[:]
    g.node.extend(kept + gr.new_nodes)
    g.initializer.extend(gr.new_inits)
    keep_above_threshold(model)
    prune(model)
    onnx.checker.check_model(model)
    return model


def keep_above_threshold(model):
    """Runs the soft-argmax and the descriptor head only for the top-K keypoints whose
    score is above ALIKED's detection threshold, which is all the toolkit keeps
    (shared/src/features/aliked.rs): on strecha's photos at 1024 px 25-35 % of the 4,096
    are under it. The outputs then have a row per such keypoint, in the same rank order
    (the first always kept, so that no tensor is empty; the decoder drops it when it is
    under the threshold). The K of the top-K stays the graph's; one broadcast of the
    descriptor norms to [K, D] becomes [1, D]."""
    g = model.graph
    topk = [n for n in g.node if n.op_type == "TopK"]
    if len(topk) != 1:
        raise RewriteError(f"expected one TopK (the keypoints' ranking), found {len(topk)}")
    topk = topk[0]
    inits = {i.name: i for i in g.initializer}
    k = numpy_helper.to_array(inits[topk.input[1]]).reshape(-1) if topk.input[1] in inits else None
    if k is None or k.size != 1:
        raise RewriteError("the TopK's K is not a constant of the graph")
    k = int(k[0])
    expands = [n for n in g.node if n.op_type == "Expand" and n.input[1] in inits
               and k in numpy_helper.to_array(inits[n.input[1]]).reshape(-1).tolist()]
    for n in expands:
        shape = numpy_helper.to_array(inits[n.input[1]]).astype(np.int64)  # a copy
        if shape.reshape(-1)[0] != k:
            raise RewriteError(f"{n.name} broadcasts to {shape.tolist()}, whose first dimension is not the keypoints'")
        shape.reshape(-1)[0] = 1
        inits[n.input[1]].CopyFrom(numpy_helper.from_array(shape, n.input[1]))
    scores, indices = topk.output[0], topk.output[1]
    ranked_scores, ranked_indices = "threshold_ranked_scores", "threshold_ranked_indices"
    topk.output[0], topk.output[1] = ranked_scores, ranked_indices
    for n in g.node:
        for j, name in enumerate(n.input):
            if name == scores:
                n.input[j] = "threshold_scores"
            elif name == indices:
                n.input[j] = "threshold_indices"
    first = np.zeros(k, dtype=bool)
    first[0] = True
    g.initializer.extend([
        numpy_helper.from_array(np.array(DETECTION_THRESHOLD, dtype=np.float32), "threshold_value"),
        numpy_helper.from_array(first, "threshold_first"),
        numpy_helper.from_array(np.array([0], dtype=np.int64), "threshold_axis"),
    ])
    make = helper.make_node
    g.node.extend([
        make("Greater", [ranked_scores, "threshold_value"], ["threshold_above"], name="threshold_above"),
        make("Or", ["threshold_above", "threshold_first"], ["threshold_kept"], name="threshold_kept"),
        make("NonZero", ["threshold_kept"], ["threshold_rows_2d"], name="threshold_rows_2d"),
        make("Squeeze", ["threshold_rows_2d", "threshold_axis"], ["threshold_rows"], name="threshold_rows"),
        make("Gather", [ranked_scores, "threshold_rows"], ["threshold_scores"], name="threshold_scores", axis=0),
        make("Gather", [ranked_indices, "threshold_rows"], ["threshold_indices"], name="threshold_indices", axis=0),
    ])
    for o in g.output:
        if o.name == scores:  # the graph's `scores` output was the TopK's own
            g.node.append(make("Identity", ["threshold_scores"], [scores], name="threshold_scores_out"))
        dims = o.type.tensor_type.shape.dim
        if dims and dims[0].HasField("dim_value") and dims[0].dim_value == k:
            dims[0].dim_param = "keypoints"
    del g.value_info[:]  # shapes inferred for K rows no longer hold


def prune(model):
    """Drops the nodes no output depends on (the full-resolution map and its norm) and
    the constants only they used; sorts the nodes so that each follows its inputs."""
    g = model.graph
    producer = {o: n for n in g.node for o in n.output}
    needed, stack, live = set(), [o.name for o in g.output], []
    while stack:
        t = stack.pop()
        n = producer.get(t)
        if n is None or id(n) in needed:
            continue
        needed.add(id(n))
        stack.extend(i for i in n.input if i)
    order, done = [], set(i.name for i in g.input) | set(i.name for i in g.initializer) | {""}
    pending = [n for n in g.node if id(n) in needed]
    while pending:
        rest = []
        for n in pending:
            if all(i in done for i in n.input):
                order.append(n)
                done.update(n.output)
            else:
                rest.append(n)
        if len(rest) == len(pending):
            raise RewriteError("the rewritten graph has a cycle or a missing input")
        pending = rest
    used = {i for n in order for i in n.input}
    inits = [i for i in g.initializer if i.name in used]
    del g.node[:]
    g.node.extend(order)
    del g.initializer[:]
    g.initializer.extend(inits)
    keep_info = {o for n in order for o in n.output}
    infos = [v for v in g.value_info if v.name in keep_info]
    del g.value_info[:]
    g.value_info.extend(infos)


def network_input(image_path):
    """The image as the graphs take it: RGB / 255, NCHW, at most 1024 pixels a side, its
    height and width cut down to multiples of 32."""
    from PIL import Image
    im = Image.open(image_path).convert("RGB")
    s = 1024 / max(im.size)
    if s < 1:
        im = im.resize((round(im.size[0] * s), round(im.size[1] * s)), Image.BILINEAR)
    w, h = im.size[0] // 32 * 32, im.size[1] // 32 * 32
    a = np.asarray(im, dtype=np.float32)[:h, :w] / 255.0
    return a.transpose(2, 0, 1)[None].copy()


def check(source, rewritten, x):
    """Both graphs on input x: the share of the source's keypoints (those above ALIKED's
    detection threshold, 0.2) that the rewrite finds within 0.01 px, the cosines of their
    descriptors, the largest score difference, and each graph's seconds (median of 5, 2 threads)."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    out = {}
    for tag, path in (("source", source), ("rewritten", rewritten)):
        s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        s.run(None, {"image": x})
        times = []
        for _ in range(5):
            t = time.perf_counter()
            r = s.run(None, {"image": x})
            times.append(time.perf_counter() - t)
        out[tag] = (r, sorted(times)[2])
    (k0, s0, d0), t0 = out["source"]
    (k1, s1, d1), t1 = out["rewritten"]
    kept = s0 > DETECTION_THRESHOLD
    k0, d0 = k0[kept], d0[kept]
    nearest = np.empty(len(k0), dtype=np.int64)
    dist = np.empty(len(k0), dtype=np.float32)
    for start in range(0, len(k0), 512):  # nearest rewritten keypoint, in blocks
        block = np.sqrt(((k0[start:start + 512, None, :] - k1[None, :, :]) ** 2).sum(-1))
        nearest[start:start + 512] = block.argmin(1)
        dist[start:start + 512] = block.min(1)
    found = dist <= 0.01
    cos = np.sort((d0[found] * d1[nearest[found]]).sum(1))
    return {"keypoints_found_within_0.01px": float(found.mean()),
            "descriptor_cosine_min": float(cos[0]), "descriptor_cosine_p1": float(cos[len(cos) // 100]),
            "score_max_abs_difference": float(np.abs(s0[kept][found] - s1[nearest[found]]).max()),
            "seconds_source": round(t0, 3), "seconds_rewritten": round(t1, 3)}


# A rewrite is written only when it keeps this parity with its source.
MIN_FOUND = 0.999
MIN_COSINE_P1 = 0.9999


def sha256_of(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def fail(message):
    print(f"aliked_sparse_head: {message}", file=sys.stderr)
    sys.exit(1)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", required=True, type=Path, help="models directory with a models.toml that has ALIKED entries (decoder = \"aliked\")")
    p.add_argument("--out", required=True, type=Path, help="directory to write the rewritten graphs and their manifest to")
    p.add_argument("--image", type=Path, help="photo to check parity on (default: MODELS/reference/input.png)")
    args = p.parse_args()
    manifest = args.models / "models.toml"
    try:
        source = tomllib.loads(manifest.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        fail(f"cannot read {manifest}: {e} (pass the models directory with --models)")
    image = args.image or args.models / "reference" / "input.png"
    try:
        x = network_input(image)
    except OSError as e:
        fail(f"cannot read the parity image {image}: {e} (pass one with --image)")
    args.out.mkdir(parents=True, exist_ok=True)
    out_dir = args.out.resolve()
    entries, written = [], 0
    for spec in source.get("model", []):
        if spec.get("derived_from"):
            continue  # variants of the source are not carried over
        src_file = (args.models / spec["file"]).resolve()
        entry = dict(spec)
        entry["file"] = os.path.relpath(src_file, out_dir)
        entries.append(entry)
        if spec.get("decoder") != "aliked":
            continue
        actual = sha256_of(src_file)
        if actual != spec["sha256"].lower():
            fail(f"{src_file} has sha256 {actual}, but {manifest} says {spec['sha256']}")
        target = out_dir / f"{src_file.stem}.sparse.onnx"
        try:
            model = rewrite(onnx.load(str(src_file)))
        except RewriteError as e:
            fail(f"{src_file}: {e}")
        tmp = target.with_suffix(".onnx.tmp")
        onnx.save(model, str(tmp))
        figures = check(src_file, tmp, x)
        figures["input_height"], figures["input_width"] = x.shape[2], x.shape[3]
        print(f"{spec['name']}: {json.dumps(figures)}")
        if figures["keypoints_found_within_0.01px"] < MIN_FOUND or figures["descriptor_cosine_p1"] < MIN_COSINE_P1:
            os.unlink(tmp)
            fail(f"{spec['name']}: the rewrite lost parity with {src_file} (found {figures['keypoints_found_within_0.01px']:.4f} "
                 f"of its keypoints within 0.01 px, need {MIN_FOUND}; 1st-percentile cosine {figures['descriptor_cosine_p1']:.6f}, need {MIN_COSINE_P1})")
        os.replace(tmp, target)
        variant = {k: v for k, v in spec.items() if k not in ("name", "file", "sha256")}
        variant = {"name": spec["name"] + "-sparse", "file": target.name, "sha256": sha256_of(target), **variant}
        variant["derived_from"] = {"name": spec["name"], "sha256": spec["sha256"].lower()}
        variant["rewrite"] = {
            "method": "scripts/aliked_sparse_head.py: the score head's first layer per scale before upsampling, "
                      "the descriptor map read at the keypoints from the four scales, the soft-argmax and descriptor head "
                      f"run only for the keypoints above the detection threshold; parity on {image.resolve()}",
            "parity": figures,
        }
        entries.append(variant)
        written += 1
    if written == 0:
        fail(f"{manifest} has no ALIKED entry (decoder = \"aliked\") to rewrite")
    text = "".join(f"# {line}\n" for line in (
        f"Written by scripts/aliked_sparse_head.py from {manifest.resolve()}.",
        "Source entries point at the source files; NAME-sparse entries are their ALIKED graphs rewritten",
        "to read the four scales at the keypoints (the same values, faster); tools use them in their stead.",
    )) + "\n" + tomli_w.dumps({"model": entries})
    tmp = out_dir / "models.toml.tmp"
    tmp.write_text(text)
    os.replace(tmp, out_dir / "models.toml")
    print(f"aliked_sparse_head: {written} rewritten graph(s), {out_dir / 'models.toml'}")


if __name__ == "__main__":
    main()
