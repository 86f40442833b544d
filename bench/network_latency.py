"""Parameter counts, multiply-accumulates and latency of each network config at 640×480 on the CPU.

For every config: parameters (segmentation / pose branch / refiner), MACs (segmentation per frame,
pose branch per object, refiner per iteration), and the latency of the full inference path
(``MPF6D.detect``: segmentation, argmax, mask post-processing, crops, pose branch, refiner with the
config's evaluation iterations) for frames with one and with three objects. Random weights cannot
segment, so a hook replaces the computed logits by ones that show 1 or 3 LineMOD-sized objects (120×120
px) — every stage still runs at its real size. For the CPU-sized configs also the training step
(forward + backward, 4 frames × 2 GT-mask instances, 2 refiner iterations) that the small config
targets (≤ ~0.3 s).

    .venv/bin/python bench/network_latency.py                 # all configs, 2 threads
    .venv/bin/python bench/network_latency.py --configs small densefusion --repeats 5
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from mpf6d.config import load_config
from mpf6d.models import build_model, count_parameters

CONFIGS = ["paper", "densefusion_full", "small", "ablation1_no_pyramid_resnet", "ablation2_two_level_fusion",
           "ablation3_no_pyramid_fusion", "densefusion"]
CPU_SIZED = {"small", "ablation1_no_pyramid_resnet", "ablation2_two_level_fusion", "ablation3_no_pyramid_fusion",
             "densefusion"}
OBJECT_PX = 120  # side of the synthetic objects, a typical LineMOD box at 640×480
NUM_CLASSES = 13  # LineMOD


def frame(H: int, W: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(1, 3, H, W, generator=g)
    depth = 0.8 + 0.2 * torch.rand(1, H, W, generator=g)
    K = torch.tensor([[[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]]])
    return rgb, depth, K


def object_boxes(n: int, H: int, W: int) -> list[tuple[int, int, int, int]]:
    """n non-overlapping 120×120 boxes spread over the frame."""
    xs = [int((i + 0.5) * W / n - OBJECT_PX / 2) for i in range(n)]
    y = H // 2 - OBJECT_PX // 2
    return [(x, y, x + OBJECT_PX, y + OBJECT_PX) for x in xs]


class FakeSegmentation:
    """Within the block, the segmentation's logits (computed as usual, then replaced) show n objects of
    classes 1..n."""

    def __init__(self, model: torch.nn.Module, n: int, H: int, W: int) -> None:
        self.seg, self.n, self.H, self.W = model.segmentation, n, H, W
        self.d = model.cfg.seg_input_downsample
        # the objects' logit beats the background's after the background bias that labels add to it
        self.obj_logit = 2.0 + max(0.0, float(model.cfg.seg_background_logit_bias or 0.0))

    def __enter__(self) -> None:
        real = self.seg.logits

        def logits(x: torch.Tensor) -> torch.Tensor:
            fake = torch.zeros_like(real(x))
            fake[:, 0] = 1.0
            for c, (x0, y0, x1, y1) in enumerate(object_boxes(self.n, self.H, self.W), start=1):
                fake[:, c, y0 // self.d : y1 // self.d, x0 // self.d : x1 // self.d] = self.obj_logit
            return fake

        self.seg.logits = logits  # instance attribute shadows the method

    def __exit__(self, *exc: object) -> None:
        del self.seg.logits


class Timing:
    """Median wall and CPU (process, all threads) seconds of repeated calls."""

    def __init__(self, wall: list[float], cpu: list[float]) -> None:
        self.wall, self.cpu = statistics.median(wall), statistics.median(cpu)

    def __str__(self) -> str:
        return f"{self.wall:.3f} ({self.cpu:.3f})"


def timed(fn, repeats: int) -> tuple[Timing, object]:
    """Timing of ``repeats`` calls after a warm-up call (oneDNN primitive creation), and the warm-up's
    result."""
    result = fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return Timing(wall, cpu), result


def macs(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 2


def bench_config(name: str, repeats: int, train_repeats: int) -> dict:
    cfg = load_config(name).model
    if name not in CPU_SIZED:
        repeats = min(repeats, 1)  # seconds per frame on 2 cores: one timed run after the warm-up
    H, W = cfg.image_size
    torch.manual_seed(0)
    model = build_model(cfg, NUM_CLASSES).eval()
    S, N = cfg.crop_size, cfg.num_points
    row: dict = {"name": name, "arch": cfg.architecture, "S": S, "N": N, "refine": cfg.refine_iters_eval,
                 "params": count_parameters(model), "p_seg": count_parameters(model.segmentation),
                 "p_pose": count_parameters(model.pose_net), "p_ref": count_parameters(model.refiner)}
    rgb, depth, K = frame(H, W)
    with torch.inference_mode():
        row["mac_seg"] = macs(lambda: model.segment(rgb))
        crop = (torch.rand(1, 3, S, S), torch.ones(1, 1, S, S), torch.rand(1, N, 3), torch.randint(0, S * S, (1, N)),
                torch.tensor([1]))
        row["mac_pose"] = macs(lambda: model.pose_net(*crop))
        row["mac_ref"] = macs(lambda: model.refiner(crop[2], torch.rand(1, model.pose_net.emb_dim, N), crop[4]))
        row["t_seg"], _ = timed(lambda: model.segment(rgb), repeats)
    for n in (1, 3):
        with FakeSegmentation(model, n, H, W):
            row[f"t_det{n}"], dets = timed(lambda: model.detect(rgb, depth, K), repeats)
        assert len(dets[0]) == n, f"{name}: expected {n} detections, got {len(dets[0])}"
    if name in CPU_SIZED:
        B = 4
        rgb4, depth4, K4 = (x.expand(B, *x.shape[1:]).contiguous() for x in (rgb, depth, K))
        boxes = object_boxes(2, H, W)
        masks = torch.zeros(2 * B, H, W, dtype=torch.bool)
        for i in range(2 * B):
            x0, y0, x1, y1 = boxes[i % 2]
            masks[i, y0:y1, x0:x1] = True
        inst_frame = torch.arange(B).repeat_interleave(2)
        inst_class = torch.arange(2 * B) % NUM_CLASSES + 1
        model.train()

        def step() -> None:
            out = model(rgb4, depth4, K4, inst_frame, inst_class, masks, refine_iters=cfg.refine_iters_train)
            loss = out.seg_logits.mean() + out.trans.mean() + out.conf.mean()
            loss = loss + sum(t.mean() for _, t in out.refined)
            model.zero_grad(set_to_none=True)
            loss.backward()

        row["t_train"], _ = timed(step, train_repeats)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", nargs="+", default=CONFIGS)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (median)")
    ap.add_argument("--train-repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, {platform.processor() or platform.machine()}, "
          f"median of {args.repeats} (1 for the full-scale configs); detect = seg + post-processing + crops + "
          f"pose + refiner (eval iterations); load average before: {os.getloadavg()[0]:.1f}")
    rows = [bench_config(n, args.repeats, args.train_repeats) for n in args.configs]
    print(f"load average after: {os.getloadavg()[0]:.1f} (other processes on the same cores inflate wall times)")
    print("\nwall seconds (CPU seconds of all threads)")
    print("| config | arch | S | N | params (seg / pose / refiner) | GMAC seg / pose per obj / refiner iter "
          "| seg | detect 1 obj | detect 3 obj | frames/s (1 obj) | train step (4×2) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        train = str(r["t_train"]) if "t_train" in r else "–"
        print(f"| {r['name']} | {r['arch']} | {r['S']} | {r['N']} | {r['params'] / 1e6:.2f} M "
              f"({r['p_seg'] / 1e6:.2f} / {r['p_pose'] / 1e6:.2f} / {r['p_ref'] / 1e6:.2f}) "
              f"| {r['mac_seg'] / 1e9:.2f} / {r['mac_pose'] / 1e9:.3f} / {r['mac_ref'] / 1e9:.4f} "
              f"| {r['t_seg']} | {r['t_det1']} | {r['t_det3']} | {1 / r['t_det1'].wall:.1f} | {train} |")
    by = {r["name"]: r for r in rows}
    for a, b in (("paper", "densefusion_full"), ("small", "densefusion")):
        if a in by and b in by:
            print(f"{a} / {b} detect time (wall): 1 obj ×{by[a]['t_det1'].wall / by[b]['t_det1'].wall:.2f}, "
                  f"3 obj ×{by[a]['t_det3'].wall / by[b]['t_det3'].wall:.2f}; MACs 1 obj "
                  f"×{(by[a]['mac_seg'] + by[a]['mac_pose']) / (by[b]['mac_seg'] + by[b]['mac_pose']):.2f} "
                  "(paper: MPF6D 0.12 s / DenseFusion 0.06 s = ×2.0, GTX 1080 Ti)")


if __name__ == "__main__":
    main()
