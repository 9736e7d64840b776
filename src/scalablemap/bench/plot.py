"""Latency vs throughput picture of `scalablemap bench serve` results (one or more JSON files)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

_SETTING_LABEL = {"max_batch_size_1": "max_batch_size 1", "batched": "batched"}


def _plot_setting(ax, res: dict, label: str, col: str) -> bool:
    """One setting's closed-loop line (p50 solid, p99 dotted, c=N annotated) and open-loop crosses; False when
    it has no closed-loop run (nothing drawn)."""
    closed = sorted(((int(c), r) for c, r in res.items() if c.isdigit()), key=lambda t: t[0])
    if not closed:
        return False
    xs = [r["samples_per_s"] for _, r in closed]
    p50 = [r["latency_ms"].get("p50", float("nan")) for _, r in closed]
    p99 = [r["latency_ms"].get("p99", float("nan")) for _, r in closed]
    ax.plot(xs, p50, "o-", color=col, label=f"{label} p50")
    ax.plot(xs, p99, "o:", color=col, alpha=0.6, label=f"{label} p99")
    for (c, _), x, y in zip(closed, xs, p50):
        ax.annotate(f"c={c}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7, color=col)
    for key, r in res.items():
        if key.startswith("open@") and r.get("ok"):
            lat = r["latency_ms"]
            ax.plot([r["samples_per_s"]] * 2, [lat["p50"], lat["p99"]], "x--", color=col, alpha=0.8)
            ax.annotate(
                f"open {key[5:]}/s", (r["samples_per_s"], lat["p99"]),
                textcoords="offset points", xytext=(4, 0), fontsize=7, color=col,
            )  # fmt: skip
    return True


def plot_serve(sources: Sequence[str | Path | dict], out_png: str | Path, title: str | None = None) -> Path:
    """One line per (result, setting): p50 latency (solid) and p99 (dotted) against samples/s, one point per
    closed-loop concurrency (annotated c=N); open-loop runs as crosses (p50 and p99 at the offered rate).
    Each source is a `bench serve --json` file or an already-loaded result dict."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=110)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    k = 0
    machines = set()
    for src in sources:
        doc = src if isinstance(src, dict) else json.loads(Path(src).read_text())
        m = doc.get("machine", {})
        machines.add(m.get("device_name") or m.get("cpu") or m.get("device", "?"))
        named = len(sources) > 1 and not isinstance(src, dict)
        tag = f"{doc.get('preset', '?')}" + (f" [{Path(src).stem}]" if named else "")
        for setting, res in doc.get("results", {}).items():
            if _plot_setting(ax, res, f"{tag} {_SETTING_LABEL.get(setting, setting)}", colors[k % len(colors)]):
                k += 1
    ax.set_xlabel("throughput (samples/s)")
    ax.set_ylabel("end-to-end HTTP latency (ms)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(
        title or f"scalablemap serve: latency vs throughput ({', '.join(sorted(map(str, machines)))})", fontsize=9
    )
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
