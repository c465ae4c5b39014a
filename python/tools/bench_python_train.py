"""The PyTorch-eager reference for `coinbench bench train`: finetuning steps of the
same encoder size plus the BC policy on random uint8 frame histories.

    python bench_python_train.py --model vit_tiny_patch16_224 --batch 16 --steps 6 --action-dim 4 --proprio-dim 4
Prints one JSON object with images (frames) per second.
"""

import argparse
import json
import time

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="vit_tiny_patch16_224")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--warmup", type=int, default=2)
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
    times = []
    for step in range(args.warmup + args.steps):
        start = time.perf_counter()
        top = (256 - c) // 2
        x = frames[:, top : top + c, top : top + c].permute(0, 3, 1, 2).float() / 255.0
        feats = encoder((x - mean) / std).view(b, 3, dim)
        fused = torch.cat([feats[:, 1] - feats[:, 0], feats[:, 2] - feats[:, 1], feats[:, 2], proprio], 1)
        loss = torch.nn.functional.mse_loss(policy(fused), target)
        optim.zero_grad()
        loss.backward()
        optim.step()
        if step >= args.warmup:
            times.append(time.perf_counter() - start)
    times.sort()
    median = times[len(times) // 2]
    print(json.dumps({"images_per_s": 3 * b / median, "step_s": median, "torch_threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
