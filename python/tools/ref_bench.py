"""PyTorch-eager side of `coinbench bench model`: the same measurements as the
Rust side, on the same models (timm ViT + ref_coin.py add-ons), printed as one
JSON object {model: {latency_ms, throughput_ips, train_ips}}.

  python ref_bench.py --models vit-b16,vit-b16+coin --threads 2 --latency-runs 10 \
      --throughput-runs 3 --train-runs 3 --throughput-batch 32 --train-batch 8 [--device cpu]
"""

import argparse
import json
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ref_coin  # noqa: E402


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, runs, device, warmup=1):
    for _ in range(warmup):
        fn()
    sync(device)
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        sync(device)
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def measure(model_id, args, device):
    torch.manual_seed(0)
    model = ref_coin.build(model_id).to(device)
    res = {}
    model.eval()
    with torch.no_grad():
        x1 = torch.randn(1, 3, 224, 224, device=device)
        res["latency_ms"] = 1000 * timed(lambda: model(x1), args.latency_runs, device, warmup=2)
        xb = torch.randn(args.throughput_batch, 3, 224, 224, device=device)
        res["throughput_ips"] = args.throughput_batch / timed(lambda: model(xb), args.throughput_runs, device)
    model.train()
    xt = torch.randn(args.train_batch, 3, 224, 224, device=device)

    def step():
        model.zero_grad(set_to_none=True)
        model(xt).square().mean().backward()

    res["train_ips"] = args.train_batch / timed(step, args.train_runs, device)
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", required=True)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--latency-runs", type=int, default=10)
    ap.add_argument("--throughput-runs", type=int, default=3)
    ap.add_argument("--train-runs", type=int, default=3)
    ap.add_argument("--throughput-batch", type=int, default=32)
    ap.add_argument("--train-batch", type=int, default=8)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    out = {m: measure(m, args, device) for m in args.models.split(",")}
    out["_torch"] = {"version": torch.__version__, "threads": torch.get_num_threads()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
