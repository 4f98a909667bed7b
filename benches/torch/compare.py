"""Joins vcdn's and PyTorch's measurements (written by run.sh into one folder) into markdown
tables: each figure side by side, vcdn's speed against PyTorch's (PyTorch ms / vcdn ms, so
above 1.0x is faster), and, where the convolutions' operations are counted, the GFLOP/s each
side reaches against the machine's measured single-precision GEMM peak.

Usage: compare.py DIR. DIR holds run.sh's rounds (round1/, round2/, ...): each figure is
the median of its rounds on each side. Standard library only.
"""
import json
import statistics
import sys
from pathlib import Path


def lines(path):
    return [json.loads(l) for l in Path(path).read_text().splitlines() if l.strip()]


def ms(v):
    """Milliseconds to three significant digits (a fused rollout step takes microseconds)."""
    return f"{v:.0f}" if v >= 100 else f"{v:.2f}" if v >= 1 else f"{v:.3f}"


def key(r):
    return (r["what"], r["batch"])


def table(title, vcdn, torch, gflop, peak, fma_peak):
    torch = {key(r): r["ms"] for r in torch}
    print(f"\n### {title}\n")
    print("| measure | batch | vcdn ms | PyTorch ms | vcdn speed vs PyTorch "
          "| vcdn GFLOP/s | PyTorch GFLOP/s | vcdn % of GEMM peak "
          "| % of FMA peak, vcdn / PyTorch |")
    print("|---|---|---|---|---|---|---|---|---|")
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
            (f"{100 * g * 1e3 / r['ms'] / fma_peak:.0f}% / "
             + (f"{100 * g * 1e3 / t / fma_peak:.0f}%" if t else "-"))
            if g and fma_peak else "-",
        ]
        print("| " + " | ".join(cells) + " |")
    return ratios


def rounds_median(dirs, name):
    """The results of file `name` in the first round, each figure's ms the median of its
    rounds (JSON objects with "results", or JSON lines)."""
    def load(d):
        text = (d / name).read_text()
        return json.loads(text) if name.endswith(".json") else lines(d / name)

    def results(doc):
        return doc["results"] if isinstance(doc, dict) else doc

    docs = [load(d) for d in dirs]
    times = {}
    for doc in docs:
        for r in results(doc):
            times.setdefault(key(r), []).append(r["ms"])
    for r in results(docs[0]):
        r["ms"] = statistics.median(times[key(r)])
    return docs[0]


def main():
    d = Path(sys.argv[1])
    rounds = sorted((p for p in d.glob("round*") if p.is_dir()), key=lambda p: int(p.name[5:]))
    if not rounds:
        sys.exit(f"compare.py: no round folders in {d}")
    print(f"each figure: the median of {len(rounds)} alternating rounds")
    perception = rounds_median(rounds, "vcdn_perception.json")
    discovery = rounds_median(rounds, "vcdn_discovery.json")
    e2e = rounds_median(rounds, "vcdn_keypoints.jsonl")
    torch_perception = rounds_median(rounds, "torch_perception.jsonl")
    torch_keypoints = rounds_median(rounds, "torch_keypoints.jsonl")
    torch_discovery = rounds_median(rounds, "torch_discovery.jsonl")
    env = json.loads((d / "torch_env.json").read_text())
    m = perception["machine"]
    peak = env["gemm_gflops"]
    # The FMA peak of vcdn's SIMD path (registers only, every thread): the roof no kernel on
    # that path can pass. The GEMM peak is one library's GEMM, which a kernel can beat.
    fma_peak = m.get("fma_peak_gflops")
    print(f"CPU: {m['cpu']}; vcdn SIMD path: {m['simd']}; PyTorch {env['torch']} CPU "
          f"capability: {env['capability']}; threads: vcdn {m['threads']}, PyTorch "
          f"{env['threads']}; single-precision GEMM peak (torch.mm {env['gemm_n']}^3): "
          f"{peak:.0f} GFLOP/s; FMA peak of the {m['simd']} path: "
          + (f"{fma_peak:.0f} GFLOP/s" if fma_peak else "not measured"))
    per_frame = next(r["gflop"] / r["batch"] for r in perception["results"]
                     if r["what"] == "keypoint detection" and r.get("gflop"))
    frames = int(e2e[0]["frames"])
    ratios = table("Perception (the Ball Transporter)",
                   perception["results"] + e2e, torch_perception + torch_keypoints,
                   lambda r: r.get("gflop") or (per_frame * frames if "end to end" in r["what"]
                                                else None), peak, fma_peak)
    ratios += table("Causal discovery (inference + dynamics at the shipped sizes)",
                    discovery["results"], torch_discovery,
                    lambda r: None, peak, fma_peak)
    if ratios:
        print(f"\nslowest figure: {min(ratios):.2f}x PyTorch; fastest: {max(ratios):.2f}x")


if __name__ == "__main__":
    main()
