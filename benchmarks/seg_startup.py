"""Segmentation bundles: what the text side adds to start-up, what a label change costs, and the numpy head.

    python -m benchmarks.seg_startup [--reps 7] [--runs 20] [--backend onnxruntime] [--threads 2] [--full-text]

1. **Start-up**, interleaved ``--reps`` times on one bundle (a tiny fixture-filled LSeg with Extenders at 64×64
   exported with the paper's 10 WoodScape labels as its default labels, built once in a temp directory, or
   ``--bundle DIR``): the image graph's own start-up (``Bundle.open``, hash check + load of the image graph, one
   warm-up inference: what a depth Session does) against the whole ``Session`` (the same, plus the tokenizer
   vocabulary read and hash-checked, the text graph loaded, and the 10 default labels encoded), and the
   text-side parts timed alone (tokenizer, text graph load, first encoding of 10 labels). Each repetition opens
   a fresh ``Bundle`` (hashes are checked once per Bundle, so each start-up pays them).
2. **Label change**: ``Session.run`` on one image, alternating a cached label list and a new list of 10 labels
   (never seen before, so its text is encoded), ``--runs`` pairs; change cost = changed − unchanged.
3. **Numpy head at 480×640** (the issue's size; independent of the bundle): logits = 1/0.07 · features ·
   embedding (E = 512, the embedding at 240×320), bilinear ×2 with align_corners, argmax, for C = 4 and 10.
4. ``--full-text``: the same start-up parts for a CLIP ViT-B/32-sized text tower (width 512, 12 layers, random
   weights; the real LSeg's text graph size), exported here to ONNX (and OpenVINO when that is the backend),
   encoding the tokens as the runtime feeds them (trimmed after the last end-of-text token) and at all 77.

The machine is shared: the load average is recorded with the numbers. Writes
``benchmarks/results/seg_startup.json``.
"""
from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import write_result

WOODSCAPE = ("road", "lane markings", "curb", "human", "cyclist", "cars", "bicycle", "motorcycle", "street sign",
             "other")


def lscpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown (lscpu not available)"
    return next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "unknown")


def build_bundle(work: Path, threads: int) -> Path:
    """The tiny LSeg bundle (fixture fill, random Extenders M = 24, 64×64, default labels: the 10 WoodScape)."""
    import torch

    from dex_edge.export.api import ExportOptions, export_bundle
    from dex_edge.export.backbones import create_backbone
    from dex_edge.export.backbones.lseg import fill_fixture_weights
    from dex_edge.export.checkpoint import ExtenderMeta, save_extenders
    from dex_edge.export.extender import ExtenderStack

    torch.set_num_threads(threads)
    ad = create_backbone("lseg", variant="tiny")
    fill_fixture_weights(ad.model)
    torch.save(ad.model.state_dict(), work / "tiny_lseg.pt")
    st = ExtenderStack.for_adapter(ad, M=24, seed=3)
    save_extenders(work / "ext.safetensors", st, ExtenderMeta.for_adapter(ad, st))
    export_bundle(ExportOptions(out=work / "bundle", backbone="lseg", weights=str(work / "tiny_lseg.pt"),
                                ckpt=str(work / "ext.safetensors"), size=(64, 64), labels=WOODSCAPE, quiet=True))
    return work / "bundle"


def _ms(t: float) -> float:
    return (time.perf_counter() - t) * 1e3


def image_startup(bundle: Path, backend: str, threads: int) -> float:
    """Bundle.open + image graph (hash-checked) load + one warm-up inference, ms."""
    from dex_edge.runtime.bundle import Bundle

    t = time.perf_counter()
    b = Bundle.open(bundle)
    g = b.graph("dex", backend, "fp32")
    be = b.load_backend(g, backend, threads, "f32" if backend == "openvino" else None)
    be.run({b.input.name: np.zeros((1, 3) + b.input.size, np.float32)})
    return _ms(t)


def text_parts(bundle: Path, backend: str, threads: int, labels: tuple[str, ...]) -> dict[str, float]:
    """The text side alone on a fresh Bundle: tokenizer, text graph load, first encoding of ``labels`` (ms)."""
    from dex_edge.runtime.bundle import Bundle
    from dex_edge.runtime.segmentation import TEXT_INPUT
    from dex_edge.runtime.tokenizer import ClipTokenizer

    b = Bundle.open(bundle)
    tok = b.manifest.segmentation["tokenizer"]
    t = time.perf_counter()
    tk = ClipTokenizer(b.file(tok["vocabulary"]), sha256=b.manifest.files[tok["vocabulary"]]["sha256"])
    b.file(tok["license"])
    t_tok = _ms(t)
    t = time.perf_counter()
    be = b.load_backend(b.text_graph(backend), backend, threads, "f32" if backend == "openvino" else None)
    t_load = _ms(t)
    t = time.perf_counter()
    be.run({TEXT_INPUT: tk.tokenize(list(labels))})
    return {"tokenizer": t_tok, "text_graph_load": t_load, "encode": _ms(t)}


def startup(bundle: Path, backend: str, threads: int, reps: int) -> dict[str, list[float]]:
    from dex_edge.runtime import Session

    res: dict[str, list[float]] = {k: [] for k in ("image", "session", "tokenizer", "text_graph_load", "encode")}
    for _ in range(reps):  # interleaved: every repetition measures each configuration once
        res["image"].append(image_startup(bundle, backend, threads))
        t = time.perf_counter()
        Session(bundle, backend=backend, threads=threads)
        res["session"].append(_ms(t))
        for k, v in text_parts(bundle, backend, threads, WOODSCAPE).items():
            res[k].append(v)
    return res


def label_change(bundle: Path, backend: str, threads: int, runs: int) -> dict[str, list[float]]:
    from dex_edge.runtime import Session

    s = Session(bundle, backend=backend, threads=threads)
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    res: dict[str, list[float]] = {"unchanged": [], "changed": [], "text_in_changed": []}
    for i in range(runs):
        t = time.perf_counter()
        s.run(img)                                           # the default labels: cached
        res["unchanged"].append(_ms(t))
        new = tuple(f"{w} {i}" for w in WOODSCAPE)          # 10 labels never encoded before
        t = time.perf_counter()
        p = s.run(img, labels=new)
        res["changed"].append(_ms(t))
        res["text_in_changed"].append(p.timings_ms["text"])
    return res


def numpy_head(reps: int = 5) -> dict[int, list[float]]:
    """label_logits + argmax at export size 480×640 (embedding 512×240×320), C = 4 and 10."""
    from dex_edge.runtime.segmentation import argmax_channels, label_logits

    rng = np.random.default_rng(0)
    emb = rng.standard_normal((512, 240, 320), dtype=np.float32)
    emb /= np.linalg.norm(emb, axis=0, keepdims=True)
    out: dict[int, list[float]] = {}
    for c in (4, 10):
        f = rng.standard_normal((c, 512), dtype=np.float32)
        f /= np.linalg.norm(f, axis=1, keepdims=True)
        argmax_channels(label_logits(emb, f, 1 / 0.07))        # warm-up
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            argmax_channels(label_logits(emb, f, 1 / 0.07))
            times.append(_ms(t))
        out[c] = times
    return out


def full_text_tower(work: Path, backend: str, threads: int, reps: int) -> dict[str, list[float]]:
    """A ViT-B/32-sized CLIP text tower (random weights) exported here; load + encode 10 labels, ms."""
    import torch
    from torch import nn

    from dex_edge.export import formats as F
    from dex_edge.export.backbones.lseg_net import CONFIGS, ClipModel, l2_normalize
    from dex_edge.runtime.backends import load_backend
    from dex_edge.runtime.segmentation import TEXT_INPUT, TEXT_OUTPUT, trim_tokens
    from dex_edge.runtime.tokenizer import tokenize

    class Text(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            torch.manual_seed(0)
            self.clip = ClipModel(CONFIGS["vitl16_384"])

        def forward(self, tokens: torch.Tensor) -> torch.Tensor:
            return l2_normalize(self.clip.encode_text(tokens), dim=-1)

    tokens = tokenize(list(WOODSCAPE))
    g = F.export_onnx(Text().eval(), torch.from_numpy(tokens), work, "text_full.onnx", (TEXT_OUTPUT,),
                      dynamic_batch=True, input_name=TEXT_INPUT, batch_axis_name="labels",
                      dynamic_input_axes={1: "tokens"})
    path = work / g.main
    if backend == "openvino":
        path = work / F.openvino_from_onnx(path, work, "text_full", fp16=False).main
    files = [path] + ([path.with_suffix(".bin")] if backend == "openvino" else [])
    res: dict[str, list[float]] = {"load": [], "encode": [], "encode_77": [],
                                   "size_mb": [sum(f.stat().st_size for f in files) / 1e6]}
    for _ in range(reps):
        t = time.perf_counter()
        be = load_backend(backend, str(path), threads, "f32" if backend == "openvino" else None,
                          weights_path=path.with_suffix(".bin") if backend == "openvino" else None)
        res["load"].append(_ms(t))
        t = time.perf_counter()
        be.run({TEXT_INPUT: trim_tokens(tokens)})            # what the runtime feeds
        res["encode"].append(_ms(t))
        t = time.perf_counter()
        be.run({TEXT_INPUT: tokens})                          # all 77 positions, for comparison
        res["encode_77"].append(_ms(t))
    return res


def _row(name: str, v: list[float]) -> list:
    a = np.asarray(v)
    return [name, f"{np.median(a):.1f}", f"{a.min():.1f}", f"{a.max():.1f}", len(a)]


def _rows(st: dict, ch: dict, head: dict, full: dict | None) -> list[list]:
    extra = [s - i for s, i in zip(st["session"], st["image"])]
    rows = [_row("image graph start-up (open, hash, load, warm-up)", st["image"]),
            _row("Session start-up (+ tokenizer, text graph, 10 labels)", st["session"]),
            _row("  text side on top (Session - image graph)", extra),
            _row("    tokenizer (vocabulary read, sha256, merges)", st["tokenizer"]),
            _row("    text graph load (sha256 + backend)", st["text_graph_load"]),
            _row("    encode 10 labels (first run)", st["encode"]),
            _row("run, labels unchanged (cached)", ch["unchanged"]),
            _row("run, 10 new labels", ch["changed"]),
            _row("  label change cost (new - unchanged)", [c - u for c, u in zip(ch["changed"], ch["unchanged"])]),
            _row("  text encoding inside the changed run", ch["text_in_changed"])]
    rows += [_row(f"numpy head 480x640, C={c} (GEMM, x2 upsample, argmax)", v) for c, v in head.items()]
    if full:
        rows += [_row(f"ViT-B/32-sized text graph load ({full['size_mb'][0]:.0f} MB)", full["load"]),
                 _row("ViT-B/32-sized text graph: encode 10 labels (trimmed tokens)", full["encode"]),
                 _row("ViT-B/32-sized text graph: encode 10 labels (all 77 tokens)", full["encode_77"])]
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", help="an existing segmentation bundle (default: build the tiny one)")
    ap.add_argument("--backend", default="onnxruntime", choices=("onnxruntime", "openvino"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--full-text", action="store_true", help="also a ViT-B/32-sized text tower")
    ap.add_argument("--out", help="result file (default benchmarks/results/seg_startup.json)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="seg-startup-") as tmp:
        work = Path(tmp)
        bundle = Path(args.bundle) if args.bundle else build_bundle(work, args.threads)
        st = startup(bundle, args.backend, args.threads, args.reps)
        ch = label_change(bundle, args.backend, args.threads, args.runs)
        head = numpy_head()
        full = full_text_tower(work, args.backend, args.threads, min(args.reps, 5)) if args.full_text else None
    rows = _rows(st, ch, head, full)
    write_result("seg_startup", ["what", "median ms", "min ms", "max ms", "n"], rows,
                 extra={"lscpu_model": lscpu_model(), "backend": args.backend, "threads": args.threads,
                        "bundle": "tiny LSeg 64x64 (built)" if not args.bundle else args.bundle,
                        "raw_ms": {"startup": st, "label_change": ch,
                                   "numpy_head_480x640": {str(k): v for k, v in head.items()},
                                   "full_text_tower": full}},
                 out=args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
