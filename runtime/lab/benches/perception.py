"""`rockstep bench perception`: ICP, index, SGBM, fusion, bound, a whole frame, warm start-up.

ICP runs side by side with a numpy/scipy reference of the same algorithm (cKDTree association,
Cauchy-weighted Gauss-Newton) and with Open3D where it happens to be installed (never a
dependency). Everything runs on one core (OpenCV threads off, numba serial).
"""
from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time

import numpy as np


def register(sub) -> None:
    p = sub.add_parser("perception", help="ICP vs numpy/scipy (and Open3D), SGBM, fusion, whole frame")
    p.add_argument("--trials", type=int, default=30, help="ICP trials (default 30)")
    p.add_argument("--frames", type=int, default=12, help="simulated frames for the whole-frame run")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--log", metavar="LOG",
                   help="instead: the worker's pipeline on a crossing's logged frames, once per "
                        "--variant, the variants interleaved frame by frame")
    p.add_argument("--variant", action="append", default=[], metavar="SECTION.KEY=V[,...]",
                   help="a configuration variant of the whole frame (or, with --log, of the "
                        "log's configuration): these keys changed; repeat the flag for more, "
                        "the variants run interleaved frame by frame (an empty one: unchanged)")
    p.set_defaults(func=run)


# -- the ICP problem of the issue: 3k source vs 20k target, 2 cm / 3 deg initial error ----------
def rock_scene(seed: int = 1, n_side: int = 141, n_source: int = 3000):
    rng = np.random.default_rng(seed)
    c = rng.uniform(0, 0.7, (25, 2))
    s = rng.uniform(0.03, 0.08, 25)
    h = rng.uniform(0.01, 0.06, 25)

    def f(x, y):
        z, gx, gy = np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)
        for (cx, cy), si, hi in zip(c, s, h):
            e = hi * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * si * si))
            z += e
            gx -= e * (x - cx) / si ** 2
            gy -= e * (y - cy) / si ** 2
        return z, gx, gy

    g = np.arange(n_side) * 0.005
    X, Y = np.meshgrid(g, g, indexing="ij")
    Z, GX, GY = f(X, Y)
    tgt = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    nrm = np.column_stack([-GX.ravel(), -GY.ravel(), np.ones(X.size)])
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    sources = []
    for _ in range(64):
        xy = rng.uniform(0.1, 0.6, (n_source, 2))
        sources.append(np.column_stack([xy, f(xy[:, 0], xy[:, 1])[0]]))
    return tgt, nrm, sources


def random_offset(rng, centre, trans_m=0.02, rot_deg=3.0) -> np.ndarray:
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = math.radians(rot_deg)
    R = np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K
    d = rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = trans_m * d / np.linalg.norm(d) + centre - R @ centre
    return T


def icp_numpy_reference(src, tree, tgt, nrm, init, max_dist=0.05, kernel=0.01, iters=30, tol=1e-5):
    """The same point-to-plane Gauss-Newton with Cauchy weights, in numpy + scipy's cKDTree."""
    T = init.copy()
    centre = src @ T[:3, :3].T + T[:3, 3]
    centre = centre.mean(axis=0)
    for it in range(1, iters + 1):
        p = src @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(p, distance_upper_bound=max_dist)
        ok = np.isfinite(d)
        q, n, pp = tgt[j[ok]], nrm[j[ok]], p[ok]
        r = np.einsum("ij,ij->i", pp - q, n)
        w = 1.0 / (1.0 + (r / kernel) ** 2)
        J = np.hstack([np.cross(pp - centre, n), n])
        A = (J * w[:, None]).T @ J
        xi = np.linalg.solve(A + 1e-12 * np.trace(A) * np.eye(6), -(J * w[:, None]).T @ r)
        th = np.linalg.norm(xi[:3])
        R = np.eye(3)
        if th > 1e-12:
            k = xi[:3] / th
            Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            R = np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx
        D = np.eye(4)
        D[:3, :3] = R
        D[:3, 3] = centre + xi[3:] - R @ centre
        T = D @ T
        if np.linalg.norm(xi[3:]) < tol and th < tol:
            break
    return T, it


def _ms(v) -> str:
    return f"{np.median(v) * 1000:8.2f}"


def bench_icp(trials: int) -> list[tuple]:
    from perception.icp import IcpParams, TargetCloud, icp_point_to_plane, pose_error, transform_points
    tgt, nrm, sources = rock_scene()
    rng = np.random.default_rng(7)
    cases = []
    for k in range(trials):
        src_true = sources[k % len(sources)]
        T = random_offset(rng, src_true.mean(axis=0))
        cases.append((transform_points(np.linalg.inv(T), src_true), T))
    rows = []
    build, t_icp, err_t, err_r, iters = [], [], [], [], []
    TargetCloud(tgt, nrm, 0.02)
    for src, T in cases:
        a = time.perf_counter()
        tc = TargetCloud(tgt, nrm, 0.02)
        b = time.perf_counter()
        r = icp_point_to_plane(src, tc, init=np.eye(4), params=IcpParams())
        c = time.perf_counter()
        build.append(b - a)
        t_icp.append(c - b)
        et, er = pose_error(r.transform, T)
        err_t.append(et)
        err_r.append(math.degrees(er))
        iters.append(r.iterations)
    rows.append(("rockstep numba", t_icp, build, err_t, err_r, iters))
    try:
        from scipy.spatial import cKDTree
    except ImportError:
        print("(scipy not installed: no numpy/scipy reference)")
    else:
        build, t_icp, err_t, err_r, iters = [], [], [], [], []
        for src, T in cases:
            a = time.perf_counter()
            tree = cKDTree(tgt)
            b = time.perf_counter()
            Te, it = icp_numpy_reference(src, tree, tgt, nrm, np.eye(4))
            c = time.perf_counter()
            build.append(b - a)
            t_icp.append(c - b)
            et, er = pose_error(Te, T)
            err_t.append(et)
            err_r.append(math.degrees(er))
            iters.append(it)
        rows.append(("numpy + scipy cKDTree", t_icp, build, err_t, err_r, iters))
    try:
        import open3d as o3d
    except ImportError:
        print("(Open3D not installed: skipped; it is optional and never a dependency)")
    else:
        pcd_t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
        pcd_t.normals = o3d.utility.Vector3dVector(nrm)
        est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
        crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)
        build, t_icp, err_t, err_r, iters = [], [], [], [], []
        for src, T in cases:
            pcd_s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
            a = time.perf_counter()
            res = o3d.pipelines.registration.registration_icp(pcd_s, pcd_t, 0.05, np.eye(4), est, crit)
            c = time.perf_counter()
            t_icp.append(c - a)
            build.append(0.0)
            et, er = pose_error(np.asarray(res.transformation), T)
            err_t.append(et)
            err_r.append(math.degrees(er))
            iters.append(0)
        rows.append(("Open3D point-to-plane", t_icp, build, err_t, err_r, iters))
    return rows


def _variant(cfg, text: str):
    from runtime import config
    over = {}
    for item in (t.strip() for t in text.split(",") if t.strip()):
        key, eq, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not (eq and dot and section in config.SECTIONS):
            raise config.ConfigError(f"--variant: {item!r}: expected SECTION.KEY=VALUE")
        import tomllib
        try:
            over[f"{section}__{name}"] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            over[f"{section}__{name}"] = value
    return config.override(cfg, **over)


def _rmse(H: np.ndarray, truth: np.ndarray) -> float:
    m = np.isfinite(H)
    return float(np.sqrt(np.mean((H[m] - truth[m]) ** 2))) if m.any() else float("nan")


def worker_on_log(path: str, variants: list[str]) -> None:
    """The onboard pipeline on a log's frames, each variant its own pipeline, the variants taking
    each frame in turn (so the machine's load falls on all alike): CPU time per frame (this
    thread) and the stage times (wall), p50 / p95."""
    from types import SimpleNamespace

    from perception.worker import OnboardPipeline, stage_durations
    from runtime import config
    from runtime.assembly import library_file, pipeline_kwargs
    from runtime.commands.replay import load_session
    from runtime.onboard import map_spec_for_course

    session = load_session(path)
    frames = sorted(session.get("frame", []), key=lambda r: r["seq"])
    if session.get("source") != "crossing" or not frames:
        raise config.ConfigError(f"--log: {path}: not a crossing log with camera frames")
    base = config.from_dict(session["config"][0]["config"])
    names = variants or [""]
    pipes = []
    for v in names:
        cfg = _variant(base, v)
        pipe = OnboardPipeline(map_spec_for_course(cfg), **pipeline_kwargs(cfg, library_file(cfg)))
        pipe.warmup()
        pipes.append(pipe)
    truth = None
    if base.camera.kind == "sim":
        from sim_backend.terrain import build_course
        sc = base.sim
        terrain = build_course(sc.terrain, sc.terrain_seed, sc.terrain_height_m, base.perception.cell_m)
        spec = pipes[0].spec
        X, Y = np.meshgrid(spec.origin_xy[0] + spec.cell_m * np.arange(spec.shape[0]),
                           spec.origin_xy[1] + spec.cell_m * np.arange(spec.shape[1]), indexing="ij")
        truth = terrain.height_at(X, Y)
    near_m = 0.4
    err2 = [[] for _ in names]           # filled (not measured) cells within near_m of the body
    ahead = [[0, 0] for _ in names]      # measured cells within 0.6 m ahead: all, over 2 cm off
    cpu = [[] for _ in names]
    filled = [0 for _ in names]
    stages = [{} for _ in names]
    for n, f in enumerate(frames):
        job = SimpleNamespace(seq=f["seq"], t_capture_s=f["t_s"], pose_guess=f["pose_guess"],
                              K=f["K"], T_body_cam=f["T_body_cam"], baseline_m=f["baseline_m"],
                              prior=f.get("prior"))
        for i, pipe in enumerate(pipes):
            t = time.thread_time()
            out = pipe.process(job, depth=f["depth"], left=f["left"], right=f["right"])
            cpu[i].append(time.thread_time() - t)
            filled[i] += int(out.stats.get("filled_cells", 0))
            if truth is not None:
                H = out.maps["heights"]
                m = np.isfinite(H) & ~np.isfinite(out.maps["measured"])
                m &= np.hypot(X - out.pose[0, 3], Y - out.pose[1, 3]) <= near_m
                err2[i].append((H[m] - truth[m]) ** 2)
                M = out.maps["measured"]
                dx, dy = X - out.pose[0, 3], Y - out.pose[1, 3]
                a = np.isfinite(M) & (dx >= 0) & (dx <= 0.6) & (np.abs(dy) <= 0.2)
                ahead[i][0] += int(a.sum())
                ahead[i][1] += int((np.abs(M[a] - truth[a]) > 0.02).sum())
            for k, v in stage_durations(out.stats).items():
                stages[i].setdefault(k, []).append(v)
        if (n + 1) % 10 == 0:
            print(f"  {n + 1}/{len(frames)} frames", flush=True)
    print(f"{len(frames)} frames of {path}, {len(names)} variants interleaved, load "
          f"{os.getloadavg()[0]:.2f}")
    ref = np.median(cpu[0])
    for i, v in enumerate(names):
        print(f"[{v or 'the log'}] CPU a frame p50 {np.median(cpu[i]) * 1e3:.1f} ms, p95 "
              f"{np.percentile(cpu[i], 95) * 1e3:.1f} ms (p50 / first variant's "
              f"{np.median(cpu[i]) / ref:.2f}); filled cells "
              f"{filled[i]}" + (f"; filled cells within {near_m} m of the body against the true "
                                 f"terrain, over every frame's map: RMSE "
                                 f"{np.sqrt(np.mean(np.concatenate(err2[i]))) * 1e3:.2f} mm; "
                                 f"measured cells within 0.6 m ahead over 2 cm off "
                                 f"{ahead[i][1]} of {ahead[i][0]}; final map's measured cells: "
                                 f"RMSE {_rmse(pipes[i].map.firm_heights(), truth) * 1e3:.2f} mm; "
                                 f"{pipes[i].map.carved} cells carved"
                                 if truth is not None else ""))
        print("    wall p50/p95 ms: " + "  ".join(
            f"{k[:-2]} {np.median(x) * 1e3:.1f}/{np.percentile(x, 95) * 1e3:.1f}"
            for k, x in stages[i].items()))


def run(args: argparse.Namespace) -> int:
    import cv2

    from perception import heightmap
    from runtime import config
    cv2.setNumThreads(1)
    if args.log:
        worker_on_log(args.log, args.variant)
        return 0
    cfg = config.load(args.config)
    for v in args.variant:
        _variant(cfg, v)                 # a bad variant fails before the long runs
    heightmap.warmup()

    print(f"ICP: 3000-point source vs 19881-point target, 2 cm / 3 deg initial error, "
          f"{args.trials} trials, one core")
    rows = bench_icp(args.trials)
    print(f"{'implementation':24} {'ICP ms':>8} {'index ms':>9} {'err mm':>8} {'err deg':>8} {'iters':>6}")
    for name, t, b, et, er, it in rows:
        print(f"{name:24} {_ms(t)} {np.median(b) * 1000:9.3f} {np.median(et) * 1000:8.4f} "
              f"{np.median(er):8.4f} {np.median(it):6.0f}")
    if len(rows) > 1:
        print(f"ratio numpy/scipy : numba = {np.median(rows[1][1]) / np.median(rows[0][1]):.1f}x")

    print()
    whole_frame(cfg, args.frames, args.variant)
    print()
    startup()
    return 0


def whole_frame(cfg, n_frames: int, variants: list[str] | None = None) -> None:
    """SGBM, clouds, ICP, fusion and bound on rendered frames of the simulated crawl; with
    variants, each its own pipeline, the variants taking each frame in turn."""
    from perception.clouds import clouds_from_depth
    from perception.heightmap import HeightMap, TerrainMapper
    from perception.icp import transform_points
    from perception.lab.mapping import CrawlParams, crawl_poses
    from runtime.app import camera_intrinsics
    from runtime.assembly import cloud_params, mapper_params
    from runtime.commands.map import FrameProcessor
    from sim_backend.camera import SimStereoCamera, mount_transform
    from sim_backend.terrain import build_course
    from sim_backend.world import SimWorld

    s, c = cfg.sim, cfg.camera
    terrain = build_course("rocks", s.terrain_seed, s.terrain_height_m, cfg.perception.cell_m)
    world = SimWorld(terrain)
    try:
        world.park_robot_out_of_view()
        cam = SimStereoCamera(world, camera_intrinsics(cfg), mount_transform(c.mount_xyz_m, c.mount_pitch_deg),
                              baseline_m=c.baseline_m, min_range_m=c.min_range_m,
                              max_range_m=c.max_range_m, mode="rendered")
        _, poses = crawl_poses(terrain.height_at, CrawlParams(start_x_m=0.0, length_m=0.02 * (n_frames - 1)))
        frames = [cam.frame_at(T) for T in poses]
        ideal = SimStereoCamera(world, cam.intrinsics, cam.T_body_cam, mode="ideal")
        depth0 = ideal.frame_at(poses[0]).depth_m
    finally:
        world.close()
    from dataclasses import replace

    from perception.stereo import StereoMatcher
    from runtime.assembly import stereo_params
    names = variants or [""]
    cfgs = [_variant(cfg, v) for v in names]
    w, h = cfg.camera.width, cfg.camera.height
    for nd in sorted({64, cfg.perception.stereo_num_disparities}):
        ms = [StereoMatcher(replace(stereo_params(cv), num_disparities=nd)) for cv in cfgs]
        sgbm = [[] for _ in cfgs]
        for f in frames:
            for i, m in enumerate(ms):
                a = time.perf_counter()
                m.disparity(f.left, f.right)
                sgbm[i].append(time.perf_counter() - a)
        for i, (v, m) in enumerate(zip(names, ms)):
            print(f"SGBM ({m.p.mode}) {w}x{h}, {nd} disparities, with masks"
                  f"{' and the half-resolution near pass' if m.near is not None else ''}"
                  f"{f' [{v}]' if v else ''}: median {_ms(sgbm[i])} ms"
                  + (f" ({np.median(sgbm[i]) / np.median(sgbm[0]):.2f} of the first)" if i else ""))

    # fusion of a full ideal frame (every pixel valid where the floor is in range)
    cp = cloud_params(cfg)
    cl = clouds_from_depth(depth0, cam.intrinsics, c.baseline_m, cam.T_body_cam, cp)
    hm = HeightMap(terrain.shape, terrain.origin_xy, terrain.cell_m)
    T_wc = poses[0] @ cam.T_body_cam
    fuse_t, bound_t = [], []
    for _ in range(10):
        a = time.perf_counter()
        pw = transform_points(T_wc, cl.fine)
        hm.fuse(pw, cl.fine_var_m2)
        b = time.perf_counter()
        hm.update_bound(T_wc[:3, 3], pw[::cfg.perception.bound_stride])
        fuse_t.append(b - a)
        bound_t.append(time.perf_counter() - b)
    print(f"fusion of one frame ({len(cl.fine)} points): median {_ms(fuse_t)} ms; line-of-sight "
          f"bound ({len(cl.fine) // cfg.perception.bound_stride} rays): median {_ms(bound_t)} ms")

    from perception.visual_odometry import VisualOdometry
    runs = []
    for cv in cfgs:
        runs.append(dict(proc=FrameProcessor(cv), vo=VisualOdometry() if cv.perception.visual_odometry else None,
                         mapper=TerrainMapper(HeightMap(terrain.shape, terrain.origin_xy, terrain.cell_m),
                                              mapper_params(cv)),
                         totals=[], cpu=[], parts={k: [] for k in ("stereo+clouds", "vo", "f2f", "target",
                                                                    "index", "icp", "fuse", "bound+carving")}))
    for k, (f, T) in enumerate(zip(frames, poses)):
        for r in runs:
            proc, vo, mapper, parts = r["proc"], r["vo"], r["mapper"], r["parts"]
            a = time.perf_counter()
            a_cpu = time.process_time()
            clouds = proc(f)
            b = time.perf_counter()
            D = None
            if vo is not None:
                D_guess = np.linalg.inv(poses[k - 1]) @ T if k else np.eye(4)
                D = vo.increment(clouds.left_grey, clouds.depth_m, clouds.K, clouds.T_body_cam, D_guess)
            c = time.perf_counter()
            _, st = mapper.integrate(clouds, poses[k - 1] @ D if D is not None else T,
                                     visual=D is not None)
            e = time.perf_counter()
            e_cpu = time.process_time()
            if k == 0:
                continue                        # the first frame has no map to align to
            r["totals"].append(e - a)
            r["cpu"].append(e_cpu - a_cpu)
            parts["stereo+clouds"].append(b - a)
            parts["vo"].append(c - b)
            for key in ("f2f", "target", "index", "icp", "fuse"):
                parts[key].append(st.timings_s.get(f"{key}_s", 0.0))
            parts["bound+carving"].append(st.timings_s.get("bound_s", 0.0))
    for i, (v, r) in enumerate(zip(names, runs)):
        desc = ", ".join(f"{k} {np.median(x) * 1000:.1f}" for k, x in r["parts"].items())
        ratio = (f"; median / the first variant's {np.median(r['totals']) / np.median(runs[0]['totals']):.2f}, "
                 f"CPU {np.median(r['cpu']) / np.median(runs[0]['cpu']):.2f}" if i else "")
        print(f"whole frame{f' [{v}]' if v else ''} (rendered pair -> SGBM -> clouds -> visual odometry -> "
              f"ICP -> fusion -> bound and carving), "
              f"{len(r['totals'])} frames: median {_ms(r['totals'])} ms ({desc} ms); the process's CPU time "
              f"per frame (one thread: what a loaded machine's wall clock inflates least) median "
              f"{_ms(r['cpu'])} ms{ratio}; load {os.getloadavg()[0]:.2f}")


def startup() -> None:
    code = ("import time; t = time.perf_counter(); from perception import heightmap; "
            "heightmap.warmup(); print(time.perf_counter() - t)")
    times = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        times.append(float(out.stdout.strip().splitlines()[-1]))
    print(f"start-up: import + warm every perception kernel from the numba cache in a fresh "
          f"process: {times[-1]:.2f} s (first run {times[0]:.2f} s)")
