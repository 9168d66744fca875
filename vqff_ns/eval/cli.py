"""``ns-vqff eval``: the paper's tables on any scene (also ``python -m vqff_ns.eval.cli``).

A thin ``main()`` over :func:`vqff_ns.eval.run.run_eval`; importing this module is cheap (the configs only).
Errors are raised as ValueError / FileNotFoundError for ``vqff_ns.scripts.vqff.run`` to print cleanly.

    ns-vqff eval --synthetic --output-dir eval/                                   # generate, quantize, evaluate
    ns-vqff eval --vqff scene.vqff --features-dir scene/features --output-dir eval/
    ns-vqff eval --vqff scene.vqff --load-config outputs/.../config.yml --localization.lerf-dir lerf/figurines
"""

from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass

from rich.console import Console

from vqff_ns.eval.config import EvalConfig

CONSOLE = Console(width=120)


@dataclass
class Eval(EvalConfig):
    """Evaluate a VQ-FF against its original maps: fidelity, superpixel vs patch ablation, LERF-protocol
    localization, memory and timings; report.json, report.md (next to the paper's numbers) and PNG plots."""

    def main(self) -> None:
        from rich.table import Table

        from vqff_ns.eval.run import run_eval

        args = sys.argv[1:]
        prefix = "ns-vqff" if args[:1] == ["eval"] else "python -m vqff_ns.eval.cli"
        command = " ".join([prefix, *(shlex.quote(a) for a in args)])
        report = run_eval(self, progress=True, command=command)
        table = Table(title=f"eval: {report['input']['description']} vs {report['input']['originals']}")
        for col in ("metric", "ours", "paper"):
            table.add_column(col)
        paper = report["paper"]
        method = report["paper_method"]["name"]
        from vqff_ns.eval.report import paper_row

        for name, fid in report["fidelity"].items():
            row = paper_row(method, name)
            p = paper["fidelity"]["rows"].get(row or "", {})
            table.add_row(
                f"fidelity {name} (reference / VQ-FF)",
                f"{fid['reference']:.3f} / {fid['vqff']:.3f}",
                f"{p['reference']:.3f} / {p['vqff']:.3f} ({row})" if p else "-",
            )
        for name, m in report["memory"]["sets"].items():
            row = paper_row(method, name)
            p = paper["memory_mb_per_frame"]["rows"].get(row or "", {})
            table.add_row(
                f"MB/frame {name} (codebook + indices)",
                f"{m['codebook_mb']:.3f} + {m['indices_mb']:.3f}",
                f"{p['codebook_mb']:.3f} + {p['indices_mb']:.3f}" if p else "-",
            )
        loc = report["localization"]
        if "methods" in loc:
            for m, r in loc["methods"].items():
                table.add_row(
                    f"localization {m} (accuracy / AP)",
                    f"{r['accuracy']:.3f} / {r['average_precision']:.3f}",
                    "curves only",
                )
        CONSOLE.print(table)
        CONSOLE.print(f"report: {report['outputs']['markdown']} and {report['outputs']['json']}")


def entrypoint() -> None:
    """``python -m vqff_ns.eval.cli``: the same command as ``ns-vqff eval``, same clean errors."""
    import tyro

    from vqff_ns.scripts.vqff import run

    sys.exit(run(tyro.cli(Eval)))


if __name__ == "__main__":
    entrypoint()
