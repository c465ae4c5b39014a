"""PyTorch-eager side of `coinbench bench model`: the same measurements as the
Rust side, on the same models (timm ViT + ref_coin.py add-ons).

It stays up for the whole benchmark so that the two sides can take turns: its first
line is {"version", "threads"}; then each request line
  {"model": "vit-b16+coin", "round": {"latency_runs": 3, "throughput_batch": 32, "train_batch": 8},
   "measure": "latency" | "throughput" | "train"}
is answered by one line {"seconds"}: the median of `latency_runs` batch-1 forwards
(after one untimed), one batch forward, or one forward+backward.

  python ref_bench.py [--threads 2] [--device cpu]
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
        torch.cuda.synchronize(device)


def timed(fn, runs, device):
    sync(device)
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        sync(device)
        out.append(time.perf_counter() - t)
    return statistics.median(out)


class Bench:
    """One model and its inputs, built on first request."""

    def __init__(self, model_id, round_, device):
        torch.manual_seed(0)
        self.device = device
        self.model = ref_coin.build(model_id).to(device)
        self.single = torch.randn(1, 3, 224, 224, device=device)
        self.batch = torch.randn(round_["throughput_batch"], 3, 224, 224, device=device)
        self.train_batch = torch.randn(round_["train_batch"], 3, 224, 224, device=device)

    def measure(self, round_, what):
        """Seconds of one measurement: 'latency' (median batch-1 forward after one
        untimed), 'throughput' (one batch forward) or 'train' (one forward+backward)."""
        model, device = self.model, self.device
        if what == "train":
            model.train()

            def step():
                model.zero_grad(set_to_none=True)
                model(self.train_batch).square().mean().backward()

            return timed(step, 1, device)
        model.eval()
        with torch.no_grad():
            if what == "latency":
                model(self.single)
                return timed(lambda: model(self.single), round_["latency_runs"], device)
            if what == "throughput":
                return timed(lambda: model(self.batch), 1, device)
        raise ValueError(f"unknown measurement {what!r}: latency, throughput or train")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda":
        # Allocations without an explicit device (inside timm or ref_coin) land on this GPU too.
        torch.cuda.set_device(device)
    print(json.dumps({"version": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
    benches = {}
    for line in sys.stdin:
        request = json.loads(line)
        model_id, round_ = request["model"], request["round"]
        if model_id not in benches:
            # One model at a time in memory: the benchmark finishes a model before the next.
            benches = {model_id: Bench(model_id, round_, device)}
        print(json.dumps({"seconds": benches[model_id].measure(round_, request["measure"])}), flush=True)


if __name__ == "__main__":
    main()
