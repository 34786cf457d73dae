#!/usr/bin/env python3
"""Writes INT8 variants of a models directory's networks, with a manifest that records them.

    .venv/bin/python scripts/quantize_models.py --models ../shared/models --out models-int8 \
        --images path/to/map/images [--only r2d2,disk] [--calibration-size 512]

For every local-feature, segmentation and depth model of `--models/models.toml`:
static INT8 quantization of the weighted nodes (Conv, ConvTranspose, Gemm, MatMul; QDQ,
per-channel int8 weights, uint8 activations, `onnxruntime.quantization.quantize_static`),
calibrated on up to `--calibration-images` of the images given (for example the map's own
database images). The nodes that must stay in float are chosen per model and checked
(`quantize_model`): each graph output whose parity with the float model fails (NaN, or
below the thresholds below) gets its head kept in float, then more nodes from both ends
of the graph, until parity passes. A variant that still fails with half of its weighted
nodes in float, or that takes more than 0.8x the float model's time, is not written
(a margin: disk with its last convolution in float measured 0.86-0.94x from run to run, r2d2
0.5-0.66x; a gate between them would write disk's variant on some runs and not on others).

Parity is measured on images not used for calibration, at `--parity-size`:
- descriptor maps (local features, several channels): cosine of the float and INT8
  vectors at the pixels the float model detects keypoints at (the top 0.5 % by its
  detection scores), median >= 0.98 and 5th percentile >= 0.90;
- one-channel maps (reliability, repeatability, heatmaps, depth): Pearson correlation >= 0.95;
- segmentation logits: per-pixel argmax agreement >= 0.95.
The figures, and each network's float and INT8 run time (median of 3, 2 threads), are printed
and written to `quantization_report.json` in the output directory, with every pass.

The output directory gets its own `models.toml`: the source entries (their files referenced
by a path relative to the output directory, hashes unchanged; rewritten graphs, such as
scripts/aliked_sparse_head.py's, carried over as they are) and, per variant, an entry
`NAME-int8` with `precision = "int8"`, `derived_from = { name, sha256 }` of the float model,
and a `quantization` table (method, calibration images, nodes kept in float, parity figures).
The toolkit pairs a variant with its float model by that record: maps built with one accept
queries run with the other (`--profile fast` picks the variants).
"""

import argparse
import hashlib
import json
import os
import statistics
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

try:
    import onnx
    import onnxruntime as ort
    import tomli_w
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process
    from PIL import Image
except ImportError as e:  # pragma: no cover - a set-up problem, said plainly
    sys.exit(f"quantize_models: {e}. Run scripts/setup.sh (it installs scripts/requirements.txt into .venv) and use .venv/bin/python")

QUANTIZED_TASKS = ("local_features", "semantic_segmentation", "monocular_depth")
WEIGHTED_OPS = ("Conv", "ConvTranspose", "Gemm", "MatMul")
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
MAX_TIME_RATIO = 0.8
MAX_PASSES = 6
DETECTION_SHARE = 0.005
THRESHOLDS = {"cosine_median": 0.98, "cosine_p5": 0.90, "pearson": 0.95, "argmax_agreement": 0.95}
VARIANT_SUFFIX = "-int8"
CALIBRATION_METHODS = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile, "entropy": CalibrationMethod.Entropy}


def fail(message):
    sys.exit(f"quantize_models: {message}")


def sha256_of(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def network_input(image, spec, longest_side, landscape_crop=False):
    """The toolkit's input contract: RGB/255 NCHW, resized and padded as the manifest says.
    With `landscape_crop` every image comes out `longest_side` x 3/4 of it (scaled to cover,
    centre crop): histogram calibration needs inputs of one shape."""
    if "fixed_size" in spec:
        h, w = spec["fixed_size"]
        image = image.resize((w, h), Image.BILINEAR)
    elif landscape_crop:
        w, h = longest_side, longest_side * 3 // 4
        s = max(w / image.size[0], h / image.size[1])
        sw, sh = max(w, round(image.size[0] * s)), max(h, round(image.size[1] * s))
        image = image.resize((sw, sh), Image.BILINEAR)
        left, top = (sw - w) // 2, (sh - h) // 2
        image = image.crop((left, top, left + w, top + h))
    else:
        w, h = image.size
        s = min(1.0, longest_side / max(w, h))
        image = image.resize((max(1, round(w * s)), max(1, round(h * s))), Image.BILINEAR)
    a = np.asarray(image, dtype=np.float32) / 255.0
    m = int(spec.get("size_multiple", 1) or 1)
    ph, pw = -(-a.shape[0] // m) * m, -(-a.shape[1] // m) * m
    a = np.pad(a, ((0, ph - a.shape[0]), (0, pw - a.shape[1]), (0, 0)), mode="edge")
    return a.transpose(2, 0, 1)[None].copy()


class Images(CalibrationDataReader):
    def __init__(self, arrays, input_name):
        self.items = iter([{input_name: a} for a in arrays])

    def get_next(self):
        return next(self.items, None)


def heads(model_path):
    """Graph output name -> the last weighted node before it (through weightless nodes)."""
    graph = onnx.load(model_path).graph
    producer = {o: n for n in graph.node for o in n.output}
    out = {}
    for o in graph.output:
        node = producer.get(o.name)
        while node is not None and node.op_type not in WEIGHTED_OPS:
            inputs = [producer[i] for i in node.input if i in producer]
            node = inputs[0] if inputs else None
        if node is not None:
            out[o.name] = node.name
    return out


def session(path, threads=2):
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def pearson(a, b):
    a, b = a.ravel().astype(np.float64), b.ravel().astype(np.float64)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return float("nan")
    a, b = a - a.mean(), b - b.mean()
    d = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / d) if d > 0 else float("nan")


def detections(float_outputs):
    """Where a local-feature model's keypoints come from: the top DETECTION_SHARE of pixels
    by the product of its one-channel outputs (reliability x repeatability, or the
    heatmap), each scaled to [0, 1]; None for models without one-channel outputs."""
    maps = [v[0, 0].astype(np.float64) for v in float_outputs.values() if v.ndim == 4 and v.shape[1] == 1]
    if not maps:
        return None
    # XFeat's reliability is on its stride-8 grid beside a full-resolution heatmap: a
    # coarser map is repeated up to the finest one's size (as its decoder samples it).
    height, width = max(m.shape for m in maps)
    score = np.ones((height, width))
    for v in maps:
        if v.shape != (height, width):
            if height % v.shape[0] or width % v.shape[1]:
                continue
            v = np.repeat(np.repeat(v, height // v.shape[0], axis=0), width // v.shape[1], axis=1)
        score *= (v - v.min()) / max(v.max() - v.min(), 1e-12)
    return score >= np.quantile(score, 1.0 - DETECTION_SHARE)


def parity(spec, name, float_out, int8_out, mask=None):
    """Figures for one output, and whether they pass THRESHOLDS. Descriptor maps are
    compared where the float model detects keypoints (`mask`), as only there are they used."""
    if not np.isfinite(int8_out).all():
        return {"finite": 0.0}, False
    channels = float_out.shape[1] if float_out.ndim == 4 else 1
    if spec["task"] == "semantic_segmentation":
        agree = float((float_out.argmax(1) == int8_out.argmax(1)).mean())
        return {"argmax_agreement": agree}, agree >= THRESHOLDS["argmax_agreement"]
    if channels > 1:
        f = float_out.reshape(channels, -1)
        q = int8_out.reshape(channels, -1)
        if mask is not None and mask.size == f.shape[1]:
            f, q = f[:, mask.ravel()], q[:, mask.ravel()]
        cos = (f * q).sum(0) / np.maximum(np.linalg.norm(f, axis=0) * np.linalg.norm(q, axis=0), 1e-12)
        med, p5 = float(np.median(cos)), float(np.percentile(cos, 5))
        return {"cosine_median": med, "cosine_p5": p5}, med >= THRESHOLDS["cosine_median"] and p5 >= THRESHOLDS["cosine_p5"]
    r = pearson(float_out, int8_out)
    return {"pearson": r}, bool(r >= THRESHOLDS["pearson"])


def run_all(sess, arrays):
    name = sess.get_inputs()[0].name
    outs = [o.name for o in sess.get_outputs()]
    results = [dict(zip(outs, sess.run(None, {name: a}))) for a in arrays]
    return outs, results


def median_time(sess, array, repeats=3):
    name = sess.get_inputs()[0].name
    sess.run(None, {name: array})  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        sess.run(None, {name: array})
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def quantize(source, target, calibration, exclude, method="minmax"):
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        # Shape inference and constant folding first, as onnxruntime advises for static
        # quantization (symbolic shape inference is skipped: the inputs have dynamic H, W).
        quant_pre_process(str(source), str(prepared), skip_symbolic_shape=True)
        quantize_static(
            str(prepared), str(target), Images(calibration, onnx.load(str(prepared)).graph.input[0].name),
            quant_format=QuantFormat.QDQ, per_channel=True, activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8, nodes_to_exclude=sorted(exclude), op_types_to_quantize=list(WEIGHTED_OPS),
            calibrate_method=CALIBRATION_METHODS[method],
        )


def weighted_nodes(model_path):
    """The weighted nodes in graph (topological) order."""
    return [n.name for n in onnx.load(model_path).graph.node if n.op_type in WEIGHTED_OPS]


def quantize_model(spec, source, target, calibration, parity_inputs, method, max_time_ratio=MAX_TIME_RATIO):
    """Quantizes, checks parity and keeps failing nodes in float; returns (float nodes,
    figures), or None when no variant both passes parity and runs faster than float.

    Pass 1 quantizes every weighted node. After a failing pass, the heads of the failing
    outputs are kept in float; when they already are, one more weighted node from each end
    of the graph (the input side and the output side, where quantization error is least
    averaged out). A variant that needs more than half of its weighted nodes in float is
    given up, as is one that runs no faster than the float model, or one still failing
    after MAX_PASSES passes."""
    float_sess = session(source)
    outs, float_results = run_all(float_sess, parity_inputs)
    t_float = median_time(float_sess, parity_inputs[0])
    outcome = {"float_seconds": round(t_float, 3), "passes": []}
    head_of = heads(source)
    weighted = weighted_nodes(source)
    exclude, widen, attempt = set(), 0, 0
    while True:
        attempt += 1
        quantize(source, target, calibration, exclude, method)
        int8_sess = session(target)
        _, int8_results = run_all(int8_sess, parity_inputs)
        figures, failing = {}, []
        for o in outs:
            per_image = [parity(spec, o, f[o], q[o], detections(f)) for f, q in zip(float_results, int8_results)]
            figures[o] = {key: min(p[0].get(key, float("nan")) for p in per_image) for key in per_image[0][0]}
            if not all(ok for _, ok in per_image):
                failing.append(o)
        shown = "; ".join(f"{o} " + ", ".join(f"{k} {v:.4f}" for k, v in f.items()) for o, f in figures.items())
        outcome["passes"].append({"float_nodes": len(exclude), "figures": figures, "failing": failing})
        print(f"  pass {attempt}: {len(exclude)} of {len(weighted)} weighted nodes in float {sorted(exclude) if len(exclude) <= 6 else ''}: {shown}" + (f"; failing: {', '.join(failing)}" if failing else ""), flush=True)
        if not failing:
            t_int8 = median_time(int8_sess, parity_inputs[0])
            outcome["int8_seconds"] = round(t_int8, 3)
            shape = "x".join(str(d) for d in parity_inputs[0].shape[2:])
            print(f"  time at {shape}: float {t_float:.3f} s, int8 {t_int8:.3f} s ({t_int8 / t_float:.2f}x)")
            if t_int8 > max_time_ratio * t_float:
                os.unlink(target)
                outcome["written"] = f"no: parity passes but it saves too little time (more than {max_time_ratio}x the float model's)"
                print(f"  not written: {outcome['written'][4:]}", file=sys.stderr)
                return None, outcome
            flat = {f"{o}_{k}": round(v, 4) for o, f in figures.items() for k, v in f.items()}
            flat["float_seconds"] = round(t_float, 3)
            flat["int8_seconds"] = round(t_int8, 3)
            outcome["written"] = "yes"
            return (sorted(exclude), flat), outcome
        new = {head_of[o] for o in failing if o in head_of} - exclude
        while not new and widen < len(weighted):
            widen += 1
            new = set(weighted[:widen] + weighted[-widen:]) - exclude
        if not new or 2 * len(exclude | new) > len(weighted) or attempt >= MAX_PASSES:
            break
        exclude |= new
    os.unlink(target)
    outcome["written"] = f"no: {', '.join(failing)} still fail parity with {len(exclude)} of {len(weighted)} weighted nodes in float"
    print(f"  not written: {outcome['written'][4:]}", file=sys.stderr)
    return None, outcome


def write_manifest(path, entries, header):
    text = "".join(f"# {line}\n" for line in header) + "\n" + tomli_w.dumps({"model": entries})
    tmp = path.with_suffix(".toml.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", required=True, type=Path, help="models directory with a models.toml (float models)")
    p.add_argument("--out", required=True, type=Path, help="directory to write the variants and their manifest to")
    p.add_argument("--images", required=True, type=Path, help="folder of calibration images (e.g. the map's database images)")
    p.add_argument("--only", default="", help="comma-separated model names (default: every local-feature, segmentation and depth model)")
    p.add_argument("--calibration-images", type=int, default=6)
    p.add_argument("--calibration-size", type=int, default=512, help="longest side of calibration inputs")
    p.add_argument("--calibration-method", choices=sorted(CALIBRATION_METHODS), default="percentile",
                   help="activation ranges: percentile (99.999 %%, the default: closest parity on all four shared models), minmax or entropy")
    p.add_argument("--parity-images", type=int, default=2)
    p.add_argument("--parity-size", type=int, default=640, help="longest side of parity inputs")
    p.add_argument("--max-time-ratio", type=float, default=MAX_TIME_RATIO,
                   help=f"write a variant only if it takes at most this share of its float model's time (default {MAX_TIME_RATIO}; "
                        "at small --parity-size the timing is noise, so a test of the parity and the record sets it high)")
    args = p.parse_args()

    manifest = args.models / "models.toml"
    try:
        source = tomllib.loads(manifest.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        fail(f"cannot read {manifest}: {e} (pass the models directory with --models)")
    if not args.images.is_dir():
        fail(f"{args.images} is not a folder of images (pass --images DIR)")
    files = sorted(f for f in args.images.iterdir() if f.suffix.lower() in IMAGE_EXTENSIONS)
    wanted = args.calibration_images + args.parity_images
    if len(files) < 2:
        fail(f"{args.images} has {len(files)} image(s); calibration needs at least 2 (one to calibrate, one to check)")
    # Spread the chosen images over the folder (name order), calibration and parity interleaved.
    picked = [files[round(i * (len(files) - 1) / max(1, wanted - 1))] for i in range(min(wanted, len(files)))]
    picked = list(dict.fromkeys(picked))
    n_parity = max(1, min(args.parity_images, len(picked) // 2))
    parity_files = picked[1::2][:n_parity]
    calibration_files = [f for f in picked if f not in parity_files]
    try:
        images = {f: Image.open(f).convert("RGB") for f in picked}
    except OSError as e:
        fail(f"cannot read a calibration image: {e}")

    only = {n.strip() for n in args.only.split(",") if n.strip()}
    models = source.get("model", [])
    unknown = only - {m["name"] for m in models}
    if unknown:
        fail(f"no model named {', '.join(sorted(unknown))} in {manifest}")
    args.out.mkdir(parents=True, exist_ok=True)
    out_dir = args.out.resolve()
    entries, written, report = [], 0, {}
    for spec in models:
        if spec.get("quantization"):
            continue  # quantized variants of the source are re-derived, not copied
        src_file = (args.models / spec["file"]).resolve()
        entry = dict(spec)
        entry["file"] = os.path.relpath(src_file, out_dir)
        entries.append(entry)
        if spec["task"] not in QUANTIZED_TASKS or (only and spec["name"] not in only) or spec.get("derived_from"):
            continue  # other variants (rewrites of a graph) are carried over as they are
        actual = sha256_of(src_file)
        if actual != spec["sha256"].lower():
            fail(f"{src_file} has sha256 {actual}, but {manifest} says {spec['sha256']}")
        print(f"{spec['name']}: calibrating on {len(calibration_files)} image(s) of {args.images}, parity on {len(parity_files)}")
        calibration = [network_input(images[f], spec, args.calibration_size, landscape_crop=True) for f in calibration_files]
        parity_inputs = [network_input(images[f], spec, args.parity_size) for f in parity_files]
        target = out_dir / f"{Path(spec['file']).stem}.int8.onnx"
        result, outcome = quantize_model(spec, src_file, target, calibration, parity_inputs, args.calibration_method, args.max_time_ratio)
        outcome["input"] = "x".join(str(d) for d in parity_inputs[0].shape[2:])
        report[spec["name"]] = outcome
        if result is None:
            continue
        float_nodes, figures = result
        variant = {k: v for k, v in spec.items() if k not in ("name", "file", "sha256")}
        variant = {"name": spec["name"] + VARIANT_SUFFIX, "file": target.name, "sha256": sha256_of(target), **variant}
        variant["precision"] = "int8"
        variant["derived_from"] = {"name": spec["name"], "sha256": spec["sha256"].lower()}
        variant["quantization"] = {
            "method": f"onnxruntime quantize_static, QDQ, per-channel int8 weights, uint8 activations, {args.calibration_method} calibration",
            "calibration": f"{len(calibration_files)} images of {args.images.resolve()}, longest side {args.calibration_size}",
            "float_nodes": float_nodes,
            "parity": figures,
        }
        entries.append(variant)
        written += 1
    write_manifest(out_dir / "models.toml", entries, [
        f"Written by scripts/quantize_models.py from {manifest.resolve()}.",
        "Float entries point at the source files; NAME-int8 entries are their INT8 variants.",
    ])
    tmp = out_dir / "quantization_report.json.tmp"
    tmp.write_text(json.dumps(report, indent=1))
    os.replace(tmp, out_dir / "quantization_report.json")
    print(f"quantize_models: {written} variant(s), {out_dir / 'models.toml'} and {out_dir / 'quantization_report.json'}")


if __name__ == "__main__":
    main()
