"""Joins vcdn's and PyTorch's measurements (written by run.sh into one folder) into markdown
tables: each figure side by side, vcdn's speed against PyTorch's (PyTorch ms / vcdn ms, so
above 1.0x is faster), and, where the convolutions' operations are counted, the GFLOP/s each
side reaches against the machine's measured single-precision GEMM peak.

Usage: compare.py DIR. Standard library only.
"""
import json
import sys
from pathlib import Path


def lines(path):
    return [json.loads(l) for l in Path(path).read_text().splitlines() if l.strip()]


def ms(v):
    """Milliseconds to three significant digits (a fused rollout step takes microseconds)."""
    return f"{v:.0f}" if v >= 100 else f"{v:.2f}" if v >= 1 else f"{v:.3f}"


def key(r):
    return (r["what"], r["batch"])


def table(title, vcdn, torch, gflop, peak):
    torch = {key(r): r["ms"] for r in torch}
    print(f"\n### {title}\n")
    print("| measure | batch | vcdn ms | PyTorch ms | vcdn speed vs PyTorch "
          "| vcdn GFLOP/s | PyTorch GFLOP/s | vcdn % of GEMM peak |")
    print("|---|---|---|---|---|---|---|---|")
    ratios = []
    for r in vcdn:
        t = torch.get(key(r))
        g = gflop(r)
        ratio = t / r["ms"] if t else None
        if ratio:
            ratios.append(ratio)
        cells = [
            r["what"], str(r["batch"]), ms(r["ms"]),
            ms(t) if t else "-",
            f"{ratio:.2f}x" if ratio else "-",
            f"{g * 1e3 / r['ms']:.0f}" if g else "-",
            f"{g * 1e3 / t:.0f}" if g and t else "-",
            f"{100 * g * 1e3 / r['ms'] / peak:.0f}%" if g and peak else "-",
        ]
        print("| " + " | ".join(cells) + " |")
    return ratios


def main():
    d = Path(sys.argv[1])
    perception = json.loads((d / "vcdn_perception.json").read_text())
    discovery = json.loads((d / "vcdn_discovery.json").read_text())
    env = json.loads((d / "torch_env.json").read_text())
    m = perception["machine"]
    peak = env["gemm_gflops"]
    print(f"CPU: {m['cpu']}; vcdn SIMD path: {m['simd']}; PyTorch {env['torch']} CPU "
          f"capability: {env['capability']}; threads: vcdn {m['threads']}, PyTorch "
          f"{env['threads']}; single-precision GEMM peak (torch.mm {env['gemm_n']}^3): "
          f"{peak:.0f} GFLOP/s")
    per_frame = next(r["gflop"] / r["batch"] for r in perception["results"]
                     if r["what"] == "keypoint detection" and r.get("gflop"))
    e2e = lines(d / "vcdn_keypoints.jsonl")
    frames = int(e2e[0]["frames"])
    ratios = table("Perception (the Ball Transporter)",
                   perception["results"] + e2e, lines(d / "torch_perception.jsonl")
                   + lines(d / "torch_keypoints.jsonl"),
                   lambda r: r.get("gflop") or (per_frame * frames if "end to end" in r["what"]
                                                else None), peak)
    ratios += table("Causal discovery (inference + dynamics at the shipped sizes)",
                    discovery["results"], lines(d / "torch_discovery.jsonl"),
                    lambda r: None, peak)
    if ratios:
        print(f"\nslowest figure: {min(ratios):.2f}x PyTorch; fastest: {max(ratios):.2f}x")


if __name__ == "__main__":
    main()
