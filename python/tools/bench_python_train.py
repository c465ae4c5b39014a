"""The PyTorch-eager reference for the training figure of `coinbench bench perf`:
finetuning steps of the same encoder size plus the BC policy on random uint8 frame
histories.

    python bench_python_train.py --model vit_tiny_patch16_224 --batch 16 --action-dim 4 --proprio-dim 4
It stays up so that the Rust side can take turns with it: its first line is
{"torch_threads"}; then each request line {"step": true} is answered by one line
{"seconds", "parts"}, the time of one training step and of its parts (crop and
normalisation, the forward pass with the loss, the backward pass, the optimiser's step),
timed as the Rust side times them.
"""

import argparse
import json
import sys
import time

import torch

# The parts of a step, in order; the Rust side (crates/train/src/bench.rs) names them alike.
PARTS = ("preprocess", "forward", "backward", "optimizer")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="vit_tiny_patch16_224")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--action-dim", type=int, default=4)
    ap.add_argument("--proprio-dim", type=int, default=4)
    ap.add_argument("--crop", type=int, default=224)
    args = ap.parse_args()

    import timm

    torch.manual_seed(0)
    encoder = timm.create_model(args.model, pretrained=False, num_classes=0).train()
    dim = encoder.num_features
    width = 3 * dim + args.proprio_dim
    layers = [torch.nn.BatchNorm1d(width)]
    for hidden in (256, 256, 256):
        layers += [torch.nn.Linear(width, hidden), torch.nn.ReLU()]
        width = hidden
    layers.append(torch.nn.Linear(width, args.action_dim))
    policy = torch.nn.Sequential(*layers).train()
    optim = torch.optim.AdamW(list(encoder.parameters()) + list(policy.parameters()), lr=1e-4, weight_decay=0.05)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)

    b, c = args.batch, args.crop
    frames = torch.randint(0, 256, (b * 3, 256, 256, 3), dtype=torch.uint8)
    proprio = torch.randn(b, args.proprio_dim)
    target = torch.randn(b, args.action_dim)
    top = (256 - c) // 2

    def step():
        marks = [time.perf_counter()]
        x = frames[:, top : top + c, top : top + c].permute(0, 3, 1, 2).float() / 255.0
        images = (x - mean) / std
        marks.append(time.perf_counter())
        feats = encoder(images).view(b, 3, dim)
        fused = torch.cat([feats[:, 1] - feats[:, 0], feats[:, 2] - feats[:, 1], feats[:, 2], proprio], 1)
        loss = torch.nn.functional.mse_loss(policy(fused), target)
        marks.append(time.perf_counter())
        optim.zero_grad()
        loss.backward()
        marks.append(time.perf_counter())
        optim.step()
        marks.append(time.perf_counter())
        parts = {name: marks[i + 1] - marks[i] for i, name in enumerate(PARTS)}
        return marks[-1] - marks[0], parts

    print(json.dumps({"torch_threads": torch.get_num_threads()}), flush=True)
    for line in sys.stdin:
        json.loads(line)
        seconds, parts = step()
        print(json.dumps({"seconds": seconds, "parts": parts}), flush=True)


if __name__ == "__main__":
    main()
