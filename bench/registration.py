"""Registration speed and memory: the robust default, the paper mode, and
the paper's method done the naive way (Open3D ``registration_icp`` per layer), in one run.

For the paper's two case sizes (152,888 model / 307 curve points and 209,705 / 826) on real
scans (noisy trim lines, sigma 0.03 mm): time per stage, total in-process time, peak traced
memory, success, and the ratio naive / robust. Then the CLI's own start-up.

    .venv/bin/python bench/registration.py [--cases 3] [--repeats 3]
    .venv/bin/python bench/registration.py --voxel-sweep   # why voxel_mm = 0.5
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import open3d as o3d

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from aligner_engine.cases import CaseSpec, DentalCase, load_scan, make_case  # noqa: E402
from aligner_engine.config import PaperConfig, RegistrationConfig  # noqa: E402
from aligner_engine.io import write_curve_csv, write_point_cloud_ply  # noqa: E402
from aligner_engine.pca import initial_states, pca_frame  # noqa: E402
from aligner_engine.registration import register  # noqa: E402
from aligner_engine.scoring import pose_is_right  # noqa: E402
from aligner_engine.se3 import make_T, pose_error  # noqa: E402
from aligner_engine.search import z_layer_offsets  # noqa: E402
from tests.conftest import scan_paths  # noqa: E402

SIZES = ((152_888, 307), (209_705, 826))
NOISE_MM = 0.03
STAGES = ("prepare", "search", "icp", "refine", "score")


def naive_paper(case: DentalCase, config: PaperConfig = PaperConfig()):  # noqa: B008
    """The paper's algorithm written the obvious way with Open3D: every ICP call and every
    distance query builds its own KD-tree. Returns (T_model_curve, {"total": wall s, "cpu": s})."""
    start, cpu = time.perf_counter(), time.process_time()
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(case.model_cloud.points))
    target = target.voxel_down_sample(config.voxel_mm)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(case.curve))
    states = initial_states(pca_frame(case.curve), pca_frame(np.asarray(target.points)))
    p2p = o3d.pipelines.registration.TransformationEstimationPointToPoint()

    def icp(T0: np.ndarray, iterations: int) -> tuple[np.ndarray, float, float]:
        criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations)
        result = o3d.pipelines.registration.registration_icp(
            source, target, config.max_initial_distance_mm, T0, p2p, criteria
        )
        moved = o3d.geometry.PointCloud(source).transform(result.transformation)
        d = np.asarray(moved.compute_point_cloud_distance(target))
        return np.asarray(result.transformation), float(d.mean()), float(d.max())

    kept = {}
    for name, T in states.items():
        moved = o3d.geometry.PointCloud(source).transform(T)
        if (
            np.asarray(moved.compute_point_cloud_distance(target)).max()
            <= config.max_initial_distance_mm
        ):
            kept[name] = T
    ranked = sorted(kept, key=lambda n: icp(kept[n], config.rank_icp_iterations)[1])
    z_axis = pca_frame(np.asarray(target.points)).axes[:, 2]
    best: tuple[float, np.ndarray] | None = None
    for name in ranked:
        layers = [
            icp(make_T(np.eye(3), dz * z_axis) @ kept[name], config.layer_icp_iterations)
            for dz in z_layer_offsets(config)
        ]
        T, mean, worst = min(layers, key=lambda x: x[1])
        if best is None or mean < best[0]:
            best = (mean, T)
        if worst <= config.accept_max_mm and mean <= config.accept_mean_mm:
            best = (mean, T)
            break
    T_final = best[1] if best is not None else states["aligned"]
    return T_final, {"total": time.perf_counter() - start, "cpu": time.process_time() - cpu}


def timed_register(case: DentalCase, config: RegistrationConfig, repeats: int):
    """Median timings over repeats, traced peak memory of one run, success."""
    runs = []
    for _ in range(repeats):
        cpu = time.process_time()
        result = register(case.model_cloud, case.curve, config)
        runs.append({**result.timings_s, "cpu": time.process_time() - cpu})
    tracemalloc.start()
    result = register(case.model_cloud, case.curve, config)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    error = pose_error(result.T_model_curve, case.T_model_curve_true, case.curve)
    timings = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    return timings, peak / 2**20, pose_is_right(error, NOISE_MM), result.status


def cli_startup(case: DentalCase) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        model, curve = Path(tmp) / "model.ply", Path(tmp) / "curve.csv"
        write_point_cloud_ply(model, case.model_cloud.points, case.model_cloud.normals)
        write_curve_csv(curve, case.curve)
        aligner = str(Path(sys.executable).with_name("aligner"))
        t = time.perf_counter()
        subprocess.run([aligner, "register", "--help"], check=True, capture_output=True)
        help_s = time.perf_counter() - t
        t = time.perf_counter()
        proc = subprocess.run(
            [aligner, "register", str(model), str(curve), "--json"], capture_output=True, text=True
        )
        wall = time.perf_counter() - t
        timings = json.loads(proc.stdout)["timings_s"]
    return {"help": help_s, "wall": wall, **timings}


def voxel_sweep(scans: list) -> None:  # type: ignore[type-arg]
    """Why voxel_mm = 0.5: 2 noisy cases per scan, robust on all, paper mode on every 4th."""
    cases = [
        make_case(
            mesh,
            labels,
            CaseSpec(
                seed=700 + 10 * s + k, n_model_points=209_705, n_curve_points=826,
                noise_sigma_mm=NOISE_MM,
            ),
        )
        for k, (mesh, labels) in enumerate(scans)
        for s in range(2)
    ]  # fmt: skip
    print(f"voxel sweep: {len(cases)} noisy 209,705/826 cases; load {os.getloadavg()[0]:.1f}")
    print(f"{'voxel mm':>8} {'method':<7} {'right':>6} {'median s':>9} {'median cpu s':>12}")
    for voxel in (0.25, 0.5, 1.0):
        for method, chosen in (("robust", cases), ("paper", cases[::4])):
            config = (
                RegistrationConfig(voxel_mm=voxel)
                if method == "robust"
                else RegistrationConfig(method="paper", paper=PaperConfig(voxel_mm=voxel))
            )
            rows = [timed_register(case, config, 1) for case in chosen]
            print(
                f"{voxel:>8} {method:<7} {sum(r[2] for r in rows):>3}/{len(rows):<2} "
                f"{statistics.median(r[0]['total'] for r in rows):>9.3f} "
                f"{statistics.median(r[0]['cpu'] for r in rows):>12.3f}"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=3, help="scans per case size")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--voxel-sweep",
        action="store_true",
        help="instead: right/time of both methods for voxel 0.25, 0.5, 1.0 mm (209,705/826)",
    )
    args = parser.parse_args()
    scans = [load_scan(p) for p in scan_paths()]
    if args.voxel_sweep:
        voxel_sweep(scans)
        return
    print(
        f"registration benchmark: {args.cases} real scans per size, noise {NOISE_MM} mm, "
        f"median of {args.repeats} runs; numpy {np.__version__}, open3d {o3d.__version__}; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (cpu s = process "
        "CPU time, which a busy shared machine does not inflate)"
    )
    header = (
        f"{'size':>14} {'method':<8} "
        + " ".join(f"{s:>8}" for s in STAGES)
        + f" {'total s':>8} {'cpu s':>8} {'peak MB':>8} {'right':>6} {'ok':>4}"
    )
    print(header)
    print("-" * len(header))
    summary = []
    for n_model, n_curve in SIZES:
        rows: dict[str, list] = {"robust": [], "paper": [], "naive": []}
        for i in range(args.cases):
            mesh, labels = scans[(i * 3) % len(scans)]
            spec = CaseSpec(
                seed=500 + i,
                n_model_points=n_model,
                n_curve_points=n_curve,
                noise_sigma_mm=NOISE_MM,
            )
            case = make_case(mesh, labels, spec)
            rows["robust"].append(timed_register(case, RegistrationConfig(), args.repeats))
            rows["paper"].append(timed_register(case, RegistrationConfig(method="paper"), 1))
            T, naive_timings = naive_paper(case)
            right = pose_is_right(pose_error(T, case.T_model_curve_true, case.curve), NOISE_MM)
            rows["naive"].append((naive_timings, float("nan"), right, "-"))
        size = f"{n_model}/{n_curve}"
        medians = {}
        for method, results in rows.items():
            stage = {
                s: statistics.median(r[0].get(s, float("nan")) for r in results) for s in STAGES
            }
            total = statistics.median(r[0]["total"] for r in results)
            cpu = statistics.median(r[0]["cpu"] for r in results)
            peak = max(r[1] for r in results)
            right = sum(r[2] for r in results)
            ok = sum(r[3] == "ok" for r in results)
            medians[method] = (total, cpu)
            cells = " ".join(f"{stage[s]:8.3f}" for s in STAGES)
            print(
                f"{size:>14} {method:<8} {cells} {total:8.3f} {cpu:8.3f} {peak:8.1f} "
                f"{right:>3}/{len(results):<2} {ok if method != 'naive' else '-':>4}"
            )
        summary.append((size, medians))
    print()
    for size, m in summary:
        print(
            f"{size}: naive paper / robust = {m['naive'][0] / m['robust'][0]:.1f}x wall, "
            f"{m['naive'][1] / m['robust'][1]:.1f}x cpu; paper mode / robust = "
            f"{m['paper'][0] / m['robust'][0]:.1f}x wall; robust {m['robust'][0]:.3f} s wall, "
            f"{m['robust'][1]:.3f} s cpu"
        )
    cli = cli_startup(case)
    print(
        f"CLI: `aligner register --help` {cli['help']:.2f} s wall; a 209,705/826 run "
        f"{cli['wall']:.2f} s wall = imports {cli['imports']:.2f} + reading files "
        f"{cli['load']:.2f} + register {cli['register']:.2f} s (+ interpreter start)"
    )
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"process max RSS (whole benchmark, incl. case generation): {rss:.0f} MB")


if __name__ == "__main__":
    main()
