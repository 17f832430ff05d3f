#!/usr/bin/env python3
"""Draws a learning curve as SVG from the JSON lines of scripts/eval-checkpoints.sh.

    plot-learning-curve.py OUT.svg LABEL=FILE.jsonl [LABEL=FILE.jsonl ...] [--batch LABEL=N ...]

Each line is one checkpoint evaluated on one size: {"step", "size", "successes", "trials",
"validation_loss", ...}. Per run and checkpoint, the successes of the paper's training sizes
and of its novel sizes are pooled; the chart shows both success rates (with 95% Wilson
intervals) and the validation loss against the images seen (step x batch size). Standard
library only.
"""
import argparse
import json
import math

TRAINING = {"4x10", "4x12", "4x14", "6x10", "6x14", "8x14", "8x16", "8x18"}
COLOURS = ["#4c72b0", "#dd8452", "#55a868", "#c44e52"]
W, H = 900, 560
LEFT, RIGHT, TOP, MID, BOTTOM = 80, 80, 60, 300, 500


def wilson(k, n, z=1.959963984540054):
    p = k / n
    d = 1 + z * z / n
    c = p + z * z / (2 * n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (c - h) / d, (c + h) / d


def points(path, batch):
    rows = [json.loads(l) for l in open(path) if l.strip()]
    out = []
    for step in sorted({r["step"] for r in rows}):
        at = [r for r in rows if r["step"] == step]
        p = {"images": step * batch, "validation": at[0].get("validation_loss")}
        for split, in_split in (("training", True), ("novel", False)):
            g = [r for r in at if (r["size"] in TRAINING) == in_split]
            k, n = sum(r["successes"] for r in g), sum(r["trials"] for r in g)
            if n:
                p[split] = (k / n, *wilson(k, n))
        out.append(p)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--batch", action="append", default=[])
    a = ap.parse_args()
    batch = {k: int(v) for k, v in (b.split("=") for b in a.batch)}
    runs = [(label, points(path, batch.get(label, 64))) for label, path in (r.split("=", 1) for r in a.runs)]
    x_max = max(p["images"] for _, ps in runs for p in ps) * 1.05
    v_max = max(p["validation"] or 0 for _, ps in runs for p in ps) * 1.1
    s_min = 0.7
    x = lambda i: LEFT + (W - LEFT - RIGHT) * i / x_max
    ys = lambda s: TOP + (MID - TOP) * (1 - (s - s_min) / (1 - s_min))
    yv = lambda v: MID + 40 + (BOTTOM - MID - 40) * (1 - v / v_max)
    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="13">',
           f'<rect width="{W}" height="{H}" fill="white"/>',
           f'<text x="{LEFT}" y="24" font-size="16">Closed-loop success (400 trials a split) and validation loss against images seen</text>']
    for s in (0.7, 0.8, 0.9, 1.0):
        svg.append(f'<line x1="{LEFT}" x2="{W-RIGHT}" y1="{ys(s):.1f}" y2="{ys(s):.1f}" stroke="#ddd"/>')
        svg.append(f'<text x="{LEFT-8}" y="{ys(s)+4:.1f}" text-anchor="end">{s:.1f}</text>')
    for t in range(5):
        v = v_max * t / 4
        svg.append(f'<line x1="{LEFT}" x2="{W-RIGHT}" y1="{yv(v):.1f}" y2="{yv(v):.1f}" stroke="#eee"/>')
        svg.append(f'<text x="{LEFT-8}" y="{yv(v)+4:.1f}" text-anchor="end">{v:.2f}</text>')
    step = 50_000
    for i in range(0, int(x_max) + 1, step):
        svg.append(f'<text x="{x(i):.1f}" y="{BOTTOM+20}" text-anchor="middle">{i//1000}k</text>')
    svg.append(f'<text x="{(LEFT+W-RIGHT)/2}" y="{BOTTOM+42}" text-anchor="middle">images seen</text>')
    svg.append(f'<text x="16" y="{(TOP+MID)/2}" transform="rotate(-90 16 {(TOP+MID)/2})" text-anchor="middle">success rate</text>')
    svg.append(f'<text x="16" y="{(MID+BOTTOM)/2+20}" transform="rotate(-90 16 {(MID+BOTTOM)/2+20})" text-anchor="middle">validation loss</text>')
    legend_y = TOP - 14
    lx = LEFT
    for ri, (label, ps) in enumerate(runs):
        c = COLOURS[ri % len(COLOURS)]
        for split, dash in (("training", ""), ("novel", "6,4")):
            pts = [(x(p["images"]), ys(p[split][0])) for p in ps if split in p]
            svg.append(f'<polyline fill="none" stroke="{c}" stroke-width="2" stroke-dasharray="{dash}" points="{" ".join(f"{a:.1f},{b:.1f}" for a, b in pts)}"/>')
            for p in ps:
                if split in p:
                    _, lo, hi = p[split]
                    px = x(p["images"])
                    svg.append(f'<line x1="{px:.1f}" x2="{px:.1f}" y1="{ys(max(lo, s_min)):.1f}" y2="{ys(hi):.1f}" stroke="{c}"/>')
                    svg.append(f'<circle cx="{px:.1f}" cy="{ys(p[split][0]):.1f}" r="3" fill="{c}"/>')
        vp = [(x(p["images"]), yv(p["validation"])) for p in ps if p["validation"] is not None]
        svg.append(f'<polyline fill="none" stroke="{c}" stroke-width="2" points="{" ".join(f"{a:.1f},{b:.1f}" for a, b in vp)}"/>')
        text = f"{label}: training sizes (solid), novel (dashed)"
        svg.append(f'<rect x="{lx}" y="{legend_y-10}" width="12" height="12" fill="{c}"/>')
        svg.append(f'<text x="{lx+18}" y="{legend_y}">{text}</text>')
        lx += 18 + 7 * len(text) + 20
    svg.append(f'<line x1="{LEFT}" x2="{LEFT}" y1="{TOP}" y2="{BOTTOM}" stroke="black"/>')
    svg.append(f'<line x1="{LEFT}" x2="{W-RIGHT}" y1="{BOTTOM}" y2="{BOTTOM}" stroke="black"/>')
    svg.append("</svg>")
    open(a.out, "w").write("\n".join(svg) + "\n")


if __name__ == "__main__":
    main()
