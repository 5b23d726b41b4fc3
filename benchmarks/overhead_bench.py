"""DEX overhead (the paper's Table 4 on this CPU): dex-profile on a --with-base bundle of the chosen model.

    python -m benchmarks.overhead_bench [--model tiny|da-small] [--runs 50] [--threads T] [--precision fp32,bf16]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from benchmarks.common import random_extenders, runnable_precisions, small_depthanything_like, write_result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="tiny", choices=("tiny", "da-small"))
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--precision", default="fp32,bf16")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    from dex_edge.export.api import ExportOptions, export_bundle
    from dex_edge.export.backbones import create_backbone
    from dex_edge.runtime.overhead import profile_bundle

    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        if a.model == "tiny":
            fam, var, w, size = "tiny", "vit", None, (224, 224)
        else:
            fam, var, w, size = "depthanything", "v2-small", str(small_depthanything_like(td / "w")), (518, 518)
        ad = create_backbone(fam, variant=var, weights=w)
        ck = random_extenders(ad, td / "ext.safetensors")
        precs, skipped = runnable_precisions(a.precision.split(","))
        export_bundle(ExportOptions(out=td / "b", backbone=fam, variant=var, weights=w, ckpt=str(ck), size=size,
                                    precisions=precs, with_base=True, quiet=True))
        rep = profile_bundle(td / "b", precisions=list(precs), runs=a.runs, warmup=5, threads=a.threads)
    print(rep)
    rows = [r for r in rep.paper_rows()] + [[f"openvino {p}", "-", "-", "-", why] for p, why in skipped]
    write_result(f"overhead_{a.model}", rep.PAPER_HEAD, rows,
                 {"report": rep.to_dict(with_samples=False), "detail_table": {"headers": rep.HEAD, "rows": rep.rows()}},
                 out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
