"""Image-tower throughput: Flax (jitted) beside open_clip torch eager, on the same device.

    python -m psljax.clip.bench [--models RN50,ViT-B-32] [--batch 1024] [--iters 20] [--json out.json]

Random weights (no hub). Flax runs float32 and bfloat16 activations (params float32); torch runs
fp32 and bf16 autocast under no_grad. Both time the tower alone on normalised 224 px input
(encode_image adds only the normalisation at 224 px). Timing: `--warmup` calls, then `--iters`
calls ended by block_until_ready / cuda synchronize. Prints a row per measurement as it goes and
rewrites the JSON after each, so a cut-off run keeps what it measured.
"""
import argparse
import json
import os
import time

# torch and JAX share the card: without this JAX would take 75% of its memory at start-up.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from envs.timing import timed  # noqa: E402


def main(argv=None):
    import open_clip
    import torch

    from psljax.clip.load import bundle_from_torch

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", default="RN50,ViT-B-32")
    parser.add_argument("--batch", type=int, default=None, help="default: 1024 on CUDA, 16 on CPU")
    parser.add_argument("--iters", type=int, default=None, help="default: 20 on CUDA, 2 on CPU")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--json", default=None, help="write the figures here as JSON")
    args = parser.parse_args(argv)

    cuda = torch.cuda.is_available()
    tdev = torch.device("cuda" if cuda else "cpu")
    batch = args.batch or (1024 if cuda else 16)
    iters = args.iters or (20 if cuda else 2)
    jdev = jax.devices()[0]
    header = {"jax_device": str(jdev.device_kind), "jax_backend": jax.default_backend(), "jax": jax.__version__,
              "torch_device": torch.cuda.get_device_name() if cuda else "cpu", "torch": torch.__version__,
              "torch_matmul_tf32": torch.backends.cuda.matmul.allow_tf32, "torch_cudnn_tf32": torch.backends.cudnn.allow_tf32,
              "jax_default_matmul_precision": str(jax.config.jax_default_matmul_precision),
              "batch": batch, "iters": iters, "image_size": 224}
    print(json.dumps(header), flush=True)
    results = {"setup": header, "rows": []}
    print(f"{'model':10s} {'impl':28s} {'images/s':>10s} {'ms/batch':>9s} {'compile s':>9s} {'rel err vs torch fp32':>22s}", flush=True)

    def record(row):
        results["rows"].append(row)
        print(f"{row['model']:10s} {row['impl']:28s} {row['images_per_s']:10.1f} {row['ms_per_batch']:9.2f} "
              f"{row.get('compile_s', float('nan')):9.2f} {row.get('rel_err', float('nan')):22.2e}", flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(results, f, indent=1)

    rng = np.random.default_rng(0)
    for name in args.models.split(","):
        torch.manual_seed(0)
        model = open_clip.create_model(name).eval()
        config = open_clip.get_model_config(name)
        x = rng.standard_normal((batch, 224, 224, 3), dtype=np.float32)
        xt = torch.from_numpy(x).permute(0, 3, 1, 2).contiguous().to(tdev)
        model = model.to(tdev)
        sync_t = (lambda x: (torch.cuda.synchronize(), x)[1]) if cuda else (lambda x: x)
        ref = None
        for impl, autocast in (("torch eager fp32", False), ("torch eager bf16 autocast", True)):
            with torch.no_grad(), torch.autocast(tdev.type, dtype=torch.bfloat16, enabled=autocast):
                t = timed(lambda: model.visual(xt), iters, sync_t, pipelined=True, warmup=args.warmup)
                seconds, out = t.median_s * iters, t.result
            out = out.float().cpu().numpy()
            ref = out if ref is None else ref
            record({"model": name, "impl": impl, "images_per_s": batch * iters / seconds,
                    "ms_per_batch": 1e3 * seconds / iters, "rel_err": float(_rel(out, ref))})
        model = model.cpu()
        del xt
        if cuda:
            torch.cuda.empty_cache()
        xj = jax.device_put(jnp.asarray(x), jdev)
        for dtype in (jnp.float32, jnp.bfloat16):
            bundle = bundle_from_torch(model, config, f"{name}/random-seed0", dtype=dtype)
            params = jax.device_put(bundle.params["image"], jdev)
            tower = jax.jit(lambda p, im, m=bundle.image_module: m.apply({"params": p}, im))
            start = time.perf_counter()
            compiled = tower.lower(params, xj).compile()
            compile_s = time.perf_counter() - start
            t = timed(lambda: compiled(params, xj), iters, pipelined=True, warmup=args.warmup)
            seconds, out = t.median_s * iters, t.result
            record({"model": name, "impl": f"flax jit {jnp.dtype(dtype).name}", "images_per_s": batch * iters / seconds,
                    "ms_per_batch": 1e3 * seconds / iters, "compile_s": compile_s,
                    "rel_err": float(_rel(np.asarray(out, np.float32), ref))})
    return results


def _rel(a, b):
    """Largest per-row relative error ||a - b|| / ||b||."""
    return (np.linalg.norm(a - b, axis=-1) / np.linalg.norm(b, axis=-1)).max()


if __name__ == "__main__":
    main()
