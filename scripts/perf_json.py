"""Collect one GPU sweep's JSON outputs (scripts/gpu_sweep.sh writes them under $OUT) into the
machine-readable record docs/perf/<date>-<device>.json that issue 10 fixes:
{"device", "date", "figures": [{"what", "size", "value", "unit", "peer", "peer_value"}]}.

  python scripts/perf_json.py SWEEP_OUT_DIR [--date 2026-12-15] [--tag session7] [--out docs/perf]
"""
from __future__ import annotations

import argparse
import datetime
import json
import os


def _load(folder: str, name: str):
    path = os.path.join(folder, name)
    return json.load(open(path)) if os.path.exists(path) else None


def figures(folder: str) -> tuple[str, list[dict]]:
    """(device, figures) from render.json, env.json, clip.json, bank.json, train.json, train_psl.json."""
    out, device = [], None

    def fig(what, size, value, unit, peer=None, peer_value=None):
        out.append({"what": what, "size": size, "value": value, "unit": unit, "peer": peer, "peer_value": peer_value})

    render = _load(folder, "render.json")
    if render:
        device = render["device"]
        peers = {p["size"]: p for p in render.get("peer_mjx", [])}
        for r in render["rows"]:
            if r["method"] != "cull":
                continue
            p = peers.get(r["size"]) if not r["shade"] else None
            fig("render_rgbd" if r["shade"] else "render_depth", r["size"], r["frames_per_s"], "frames/s",
                "mjx.ray vmapped (depth, B=%d)" % p["B"] if p else None, p["mjx_frames_per_s"] if p else None)
    env = _load(folder, "env.json")
    if env:
        device = device or env.get("device")
        names = {"(a) motion + collision": "motion_collision", "(a) step without render": "step_no_render",
                 "(b) render rgb-d": "env_render_rgbd", "(c) full step_batch": "step_batch"}
        for r in env["rows"]:
            if r["what"] in names:
                fig(names[r["what"]], r["size"], r["steps_per_s"], "frames/s" if r["size"] else "env-steps/s")
    clip = _load(folder, "clip.json")
    if clip:
        rows = {(r["model"], r["impl"]): r["images_per_s"] for r in clip["rows"]}
        for model, what in (("RN50", "clip_rn50"), ("ViT-B-32", "clip_vitb32")):
            for impl in ("flax jit float32", "flax jit bfloat16"):
                if (model, impl) in rows:
                    peer = "torch eager bf16 autocast" if "bfloat16" in impl else "torch eager fp32"
                    fig(what, 224, rows[(model, impl)], "images/s", f"{peer} ({impl} ours)", rows.get((model, peer)))
    bank = _load(folder, "bank.json")
    if bank:
        best = max(bank["rows"], key=lambda r: r["bank_gb_per_s"])
        fig("sei", None, best["queries_per_s"], "queries/s", f"bank read GB/s {best['bank_gb_per_s']:.0f} vs column-sum "
            f"read GB/s (batch {best['batch']})", bank["read_gb_per_s"])
    for name, what in (("train.json", "train_light"), ("train_psl.json", "train_psl")):
        t = _load(folder, name)
        if t:
            device = device or t.get("device")
            fig(what, t["image_size"], t["train_frames_per_s"], "frames/s", "env-only step_batch, same run",
                t["env_frames_per_s"])
    return device or "unknown", out


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder")
    p.add_argument("--date", default=datetime.date.today().isoformat())
    p.add_argument("--out", default="docs/perf")
    p.add_argument("--tag", default="", help="inserted after the date, for a second sweep on one day")
    args = p.parse_args(argv)
    device, figs = figures(args.folder)
    os.makedirs(args.out, exist_ok=True)
    device = device.removeprefix("gpu:")  # envs.bench names the platform too
    stem = "-".join(x for x in (args.date, args.tag, device.replace(" ", "_")) if x)
    path = os.path.join(args.out, f"{stem}.json")
    if os.path.exists(path):
        raise SystemExit(f"{path} exists: pick another --tag rather than overwrite an earlier sweep")
    with open(path, "w") as f:
        json.dump({"device": device, "date": args.date, "figures": figs}, f, indent=1)
    print(f"wrote {path}: {len(figs)} figures")
    return path


if __name__ == "__main__":
    main()
