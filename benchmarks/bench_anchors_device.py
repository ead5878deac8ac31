"""The anchor filter's cost on a device: ``trusted_anchors`` against the Poisson prior it feeds, and a graph check.

``benchmarks/bench_anchors.py`` measures what the filter does on the real samples (one CPU thread); this script
measures what it costs where the model runs: on ``--device`` (``cuda`` on the GPU machine, ``cpu`` for a rehearsal),
a 352x1216 frame (KITTI-DC frame 5 of ``../shared/data`` when present, else a simulated 64-beam street scan), batch 1
and 8, median of ``--repeats`` timed runs after two warm-ups, synchronised before every clock read. Rows:

* ``trusted_anchors`` with the KITTI defaults (no calibration), with the calibration (``K``) and with ``K`` and the
  image cue (``image=``, the frame's colour image);
* the Poisson prior (``PoissonPrior``) on the default path and on the sync-free path, the reference for the ratio.

On CUDA the script also captures ``trusted_anchors`` (with ``K``, and with ``K`` and the image) in a CUDA graph,
replays it on a new frame copied into the captured inputs, and checks the mask equals the eager one: the filter reads
nothing on the host (docs/anchors.md, "Implementation"). A failed capture or a different mask is printed and the exit
status is 1.

Run: ``python benchmarks/bench_anchors_device.py --device cuda`` (about a minute; ``benchmarks/gpu_check.sh`` runs it).
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from oasis_modules import PoissonPrior  # noqa: E402
from oasis_modules.anchors import trusted_anchors  # noqa: E402
from oasis_modules.data.crop import KITTI_CROP, crop_window  # noqa: E402
from oasis_modules.synthetic import surrogate_relative_map  # noqa: E402

SHARED = ROOT.parent / "shared" / "data" / "kitti_dc"
K_CROP = torch.tensor([[721.5377, 0.0, 596.5593], [0.0, 721.5377, 149.854], [0.0, 0.0, 1.0]])  # bench_anchors' K_CROP


def _frame() -> tuple[torch.Tensor, torch.Tensor, str]:
    """A (1, 1, 352, 1216) sparse LiDAR map in metres, its (1, 3, 352, 1216) image in [0, 1], and their source."""
    path = SHARED / "velodyne_raw" / "0000000005.png"
    if path.is_file():
        from oasis_modules.data._io import read_depth_png, read_rgb

        full = torch.from_numpy(read_depth_png(path, 256.0))[None, None]
        rgb = torch.from_numpy(read_rgb(SHARED / "image" / "0000000005.png")).permute(2, 0, 1)[None].float() / 255
        (h, w), (top, left) = KITTI_CROP, crop_window(*full.shape[-2:], KITTI_CROP, mode="bottom")
        crop = (..., slice(top, top + h), slice(left, left + w))
        return full[crop].contiguous(), rgb[crop].contiguous(), "KITTI-DC frame 0000000005 (crop)"
    from oasis_modules.synthetic.lidar import simulate_lidar
    from oasis_modules.synthetic.scenes import street_scene

    scene = street_scene(0, *KITTI_CROP)
    return simulate_lidar(scene).reshape(1, 1, *KITTI_CROP), scene.image, "simulated street scan (seed 0)"


def _time(call, device: torch.device, repeats: int) -> float:
    """Median milliseconds of ``repeats`` runs after two warm-ups, synchronised around each."""
    for _ in range(2):
        call()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        call()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _graph_check(frames: list[tuple], K: torch.Tensor, with_image: bool) -> str:
    """Capture the filter in a CUDA graph, replay it on each ``(sparse, image)``; '' if the masks equal eager ones."""
    static, static_image = frames[0][0].clone(), frames[0][1].clone()

    def call(s, i):
        return trusted_anchors(s, intrinsics=K, image=i if with_image else None)

    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):  # warm-up on a side stream, as capture requires
        for _ in range(2):
            call(static, static_image)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = call(static, static_image)
    for sparse, image in frames:
        static.copy_(sparse)
        static_image.copy_(image)
        graph.replay()
        torch.cuda.synchronize()
        if not torch.equal(captured, call(sparse, image)):
            return "the replayed mask differs from the eager one"
    return ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--batches", default="1,8", help="comma-separated batch sizes")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(1)
    one, one_image, source = _frame()
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} thread"
    print(f"# bench_anchors_device: torch {torch.__version__}, {name}; {source}, 352x1216\n")
    print("| batch | call | ms (median) | ratio to the default prior |")
    print("| ---: | --- | ---: | ---: |")
    K = K_CROP.to(device)
    default, sync_free = PoissonPrior(d_max=80.0), PoissonPrior(d_max=80.0, sync_free=True)
    checks = []
    for batch in (int(b) for b in args.batches.split(",")):
        sparse = one.expand(batch, -1, -1, -1).contiguous().to(device)
        image = one_image.expand(batch, -1, -1, -1).contiguous().to(device)
        relative = surrogate_relative_map(one, 1.0, 0).expand(batch, -1, -1, -1).contiguous().to(device)
        calls = {
            "trusted_anchors (defaults, no K)": lambda s=sparse: trusted_anchors(s),
            "trusted_anchors (K)": lambda s=sparse: trusted_anchors(s, intrinsics=K),
            "trusted_anchors (K, image)": lambda s=sparse, i=image: trusted_anchors(s, intrinsics=K, image=i),
            "Poisson prior (default path)": lambda s=sparse, r=relative: default(r, s),
            "Poisson prior (sync-free)": lambda s=sparse, r=relative: sync_free(r, s),
        }
        times = {label: _time(call, device, args.repeats) for label, call in calls.items()}
        reference = times["Poisson prior (default path)"]
        for label, ms in times.items():
            print(f"| {batch} | {label} | {ms:.2f} | {ms / reference:.3f}x |")
        if device.type == "cuda":
            flipped = (torch.flip(sparse, dims=[-1]).contiguous(), torch.flip(image, dims=[-1]).contiguous())
            for with_image in (False, True):
                problem = _graph_check([(sparse, image), flipped], K, with_image)
                checks.append((f"{batch}{', image' if with_image else ''}", problem))
    for batch, problem in checks:
        print(f"\nCUDA graph, batch {batch}: {problem or 'captured, replayed on two frames, masks equal to eager'}")
    return 1 if any(problem for _, problem in checks) else 0


if __name__ == "__main__":
    raise SystemExit(main())
