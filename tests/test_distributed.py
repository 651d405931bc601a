"""The study and FDK on a Dask cluster (cbct.distributed), on a LocalCluster of 2 processes.

Truths used: a serial run of the same study (every metric equal to float tolerance, the same
partial/ files), a worker killed at the start of a task (the study still equals the serial run
and partial/ holds each task once, no temporaries), resume across runs (files of finished tasks
untouched), and the single-process cbct.fdk for the z-slab reconstruction (file and in-memory
projections, the CLI).  Kept small: 16^3, 30 views, 2 cases, 1 seed.
"""

from __future__ import annotations

import json
import os
import socket

import numpy as np
import pytest

pytest.importorskip("distributed")

from cbct import fdk, io  # noqa: E402
from cbct.cli import main  # noqa: E402
from cbct.distributed import cluster_client, crop_rows, fdk_on_cluster, parse_cluster, slab_rows  # noqa: E402
from cbct.geometry import VolumeGrid, circular_geometry  # noqa: E402
from cbct.study import METRIC_NAMES, StudyConfig, run_study  # noqa: E402

CONFIG = StudyConfig(size=16, views=30, seeds=1, cases=(2, 3), mtf=False, device="cpu")


@pytest.fixture(scope="module")
def client():
    with cluster_client("local:2", device="cpu") as c:
        yield c


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    return run_study(CONFIG, str(out)), out


def _assert_same_results(results, reference):
    assert [c["case"] for c in results["cases"]] == [c["case"] for c in reference["cases"]]
    for mine, theirs in zip(results["cases"], reference["cases"]):
        for ref in ("vs_gold", "vs_phantom"):
            for key in METRIC_NAMES:
                np.testing.assert_allclose(mine[ref][key]["mean"], theirs[ref][key]["mean"], rtol=1e-6, atol=1e-9,
                                           err_msg=f"case {mine['case']} {ref} {key}")


def _partial_files(out):
    return sorted(os.listdir(os.path.join(out, "partial")))


def _centre(out, name):
    with np.load(os.path.join(out, "partial", name)) as data:
        return data["centre"]


def test_parse_cluster_specs():
    assert parse_cluster("local:2") == ("local", 2)
    assert parse_cluster("tcp://10.0.0.5:8786") == ("address", "tcp://10.0.0.5:8786")
    for bad in ("local:0", "local:", "tcp://host", "tcp://host:99999", "http://host:8786", "2"):
        with pytest.raises(ValueError, match="^--cluster: "):
            parse_cluster(bad)


def test_study_on_cluster_equals_serial(client, serial, tmp_path):
    reference, ref_out = serial
    results = run_study(CONFIG, str(tmp_path), client=client)
    _assert_same_results(results, reference)
    assert results["cluster"]["workers"] == 2
    assert _partial_files(tmp_path) == _partial_files(ref_out) == ["case2_seed0.npz", "case3_seed0.npz", "gold.npz"]
    for name in ("case2_seed0.npz", "case3_seed0.npz"):
        np.testing.assert_allclose(_centre(tmp_path, name), _centre(ref_out, name), rtol=1e-5, atol=1e-6)


def test_killed_worker_loses_and_duplicates_nothing_and_resume_reuses(client, serial, tmp_path):
    """A worker dies as a case task starts executing: Dask reruns the task elsewhere, the results
    equal the serial run's, partial/ holds each task once; a resumed run then recomputes nothing."""
    from distributed import WorkerPlugin

    marker = str(tmp_path / "killed")

    def make_plugin():
        class KillOnce(WorkerPlugin):  # defined here so that it travels by value to the workers
            name = "cbct-test-kill-once"

            def transition(self, key, start, finish, **kwargs):
                if finish == "executing" and "-case" in str(key):
                    try:
                        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                    except FileExistsError:
                        return
                    with open(marker, "w") as fh:
                        fh.write(str(key))
                    os.kill(os.getpid(), 9)

        return KillOnce()

    client.register_plugin(make_plugin())
    try:
        out = tmp_path / "out"
        results = run_study(CONFIG, str(out), client=client)
    finally:
        client.unregister_worker_plugin("cbct-test-kill-once")
    killed = open(marker).read()
    assert "-case" in killed  # a worker did die running a case task
    reference, _ = serial
    _assert_same_results(results, reference)
    assert _partial_files(out) == ["case2_seed0.npz", "case3_seed0.npz", "gold.npz"]  # once each, no temporaries
    client.wait_for_workers(2, timeout=60)  # the nanny restarted the killed worker

    # resume across runs: a run that lost one task's file recomputes that one and no other
    before = {name: os.stat(out / "partial" / name).st_mtime_ns for name in _partial_files(out)}
    os.remove(out / "partial" / "case3_seed0.npz")
    again = run_study(CONFIG, str(out), client=client, resume=True)
    _assert_same_results(again, reference)
    after = {name: os.stat(out / "partial" / name).st_mtime_ns for name in _partial_files(out)}
    assert after["gold.npz"] == before["gold.npz"] and after["case2_seed0.npz"] == before["case2_seed0.npz"]
    assert "case3_seed0.npz" in after


def test_study_cli_on_cluster_prints_dashboard_and_counts_tasks(client, serial, tmp_path, capsys):
    out = tmp_path / "cli"
    status = main(["study", "--size", "16", "--views", "30", "--seeds", "1", "--cases", "2,3", "--no-mtf",
                   "--device", "cpu", "--cluster", client.scheduler.address, "--out", str(out)])
    assert status == 0
    err = capsys.readouterr().err
    assert "Dask dashboard: " in err and f"scheduler {client.scheduler.address}, 2 worker(s)" in err
    assert "study (tasks): 3/3" in err  # one bar: the gold standard and two cases
    _assert_same_results(json.loads((out / "results.json").read_text()), serial[0])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dead_scheduler_refused_in_one_line(tmp_path, capsys):
    import dask

    address = f"tcp://127.0.0.1:{_free_port()}"
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        status = main(["study", "--size", "16", "--views", "30", "--seeds", "1", "--no-mtf", "--cluster", address,
                       "--out", str(tmp_path / "dead")])
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"cbct study: error: --cluster: no Dask scheduler answers at {address}"), err
    assert not (tmp_path / "dead").exists()  # refused before any work


def _scan(n_views=30, shape=(24, 24)):
    import phantoms

    grid = VolumeGrid((20, 16, 16), 1.0)
    angles = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    geometry = circular_geometry(angles, 300.0, 500.0, (1.5, 1.5), shape)
    projections = phantoms.shepp_logan_3d(fov_mm=16).line_integrals(geometry, device="cpu")
    return projections, geometry, grid


def test_slab_rows_cover_exactly_what_the_slab_needs():
    projections, geometry, grid = _scan()
    slab = VolumeGrid((4, 16, 16), 1.0, (grid.origin_mm[0], grid.origin_mm[1], grid.origin_mm[2]))  # the lowest planes
    r0, r1 = slab_rows(geometry, slab)
    assert 0 == r0 < r1 < geometry.nv  # the bottom slab needs the bottom rows only
    # the rows' geometry is the same detector: FDK of the slab from those rows equals FDK of the slab from all rows
    whole = fdk(projections, geometry, slab, device="cpu")
    cropped = fdk(projections[:, r0:r1], crop_rows(geometry, r0, r1), slab, device="cpu")
    np.testing.assert_allclose(cropped, whole, rtol=0, atol=1e-5 * np.abs(whole).max())
    # half of those rows and the slab misses data: the rows left out are not needed, those kept are
    half = r0 + (r1 - r0) // 2
    tight = fdk(projections[:, r0:half], crop_rows(geometry, r0, half), slab, device="cpu")
    assert np.abs(tight - whole).max() > 1e-3 * np.abs(whole).max()


def test_fdk_on_cluster_equals_fdk(client, tmp_path):
    projections, geometry, grid = _scan()
    reference = fdk(projections, geometry, grid, device="cpu")
    io.write_projections(tmp_path / "p.raw", projections, geometry)
    info = fdk_on_cluster(client, str(tmp_path / "p.raw"), geometry, grid, tmp_path / "v.h5", slab_planes=6, device="cpu")
    assert [s[:2] for s in info["slabs"]] == [(0, 6), (6, 12), (12, 18), (18, 20)]
    assert info["slabs"][0][3] < geometry.nv  # the first slab reads part of the rows
    assert info["bytes_read"] == sum(4 * views * rows * geometry.nu for _, _, views, rows in info["slabs"])
    volume, vgrid = io.read_volume(tmp_path / "v.h5")  # one dataset: the virtual dataset over the slab files
    assert vgrid == grid
    np.testing.assert_allclose(volume, reference, rtol=0, atol=1e-5 * np.abs(reference).max())
    assert sorted(os.listdir(tmp_path / "v.h5.slabs")) == ["z00000-00005.h5", "z00006-00011.h5", "z00012-00017.h5",
                                                           "z00018-00019.h5"]
    # in-memory projections: each slab's rows go to its worker
    fdk_on_cluster(client, projections, geometry, grid, tmp_path / "w.h5", slab_planes=7, device="cpu")
    np.testing.assert_allclose(io.read_volume(tmp_path / "w.h5")[0], reference, rtol=0,
                               atol=1e-5 * np.abs(reference).max())


def _backproject_config(folder, projections, geometry, grid, output="out.h5"):
    io.write_poses(folder / "poses.txt", geometry)
    io.write_raw(folder / "proj.raw", projections)
    nv, nu = geometry.shape
    (folder / "scan.cfg").write_text(
        "input file volume: proj.raw\ninput file geometry: poses.txt\n"
        f"output file: {output}\nnumber of projections: {geometry.n_views}\nvoxel size (isotropic): 1\n"
        f"isocenter: {grid.origin_mm[0]}\ndetector element size x (mm): 1.5\ndetector element size y (mm): 1.5\n"
        f"number of detectors x: {nu}\nnumber of detectors y: {nv}\nsource to isocenter: 300\n"
        f"isocenter to detector: 200\nvolume size: {grid.nx}\n")
    return folder / "scan.cfg"


def test_backproject_cli_on_cluster_equals_fdk_and_refuses_what_does_not_apply(client, tmp_path, capsys):
    from cbct.config import load_config

    projections, geometry, _ = _scan()
    grid = VolumeGrid(16, 1.0)
    cfg = _backproject_config(tmp_path, projections, geometry, grid)
    loaded = load_config(str(cfg))
    reference = fdk(projections, loaded.geometry, loaded.grid, device="cpu")
    address = client.scheduler.address
    assert main(["backproject", str(cfg), "--cluster", address, "--slab-planes", "5", "--device", "cpu"]) == 0
    err = capsys.readouterr().err
    assert "Dask dashboard: " in err and "4 slab(s) written" in err
    volume, _ = io.read_volume(tmp_path / "out.h5")
    np.testing.assert_allclose(volume, reference, rtol=0, atol=1e-5 * np.abs(reference).max())
    for extra, message in ((["--slab-planes", "4"], "--slab-planes: only used with --cluster"),
                           (["--cluster", address, "--memory", "1GB"], "--memory: not used with --cluster"),
                           (["--cluster", "local:x"], "--cluster: expected local:N")):
        assert main(["backproject", str(cfg), *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
    raw_cfg = _backproject_config(tmp_path, projections, geometry, grid, output="out.raw")
    assert main(["backproject", str(raw_cfg), "--cluster", address]) == 2
    assert "a reconstruction on a cluster writes HDF5" in capsys.readouterr().err


def test_local_workers_get_one_gpu_each_round_robin_and_a_share_of_the_cores():
    from cbct.distributed import local_worker_specs

    specs = local_worker_specs(3, gpus=["2", "5"], cpu_threads=4)
    envs = [spec["options"]["env"] for spec in specs.values()]
    assert [e["CUDA_VISIBLE_DEVICES"] for e in envs] == ["2", "5", "2"]  # the parent's visible GPUs, in turn
    assert all(e["CBCT_CPU_THREADS"] == "4" and spec["options"]["nthreads"] == 1
               for e, spec in zip(envs, specs.values()))
    cpu_only = local_worker_specs(2, gpus=[])
    assert all("CUDA_VISIBLE_DEVICES" not in spec["options"]["env"] for spec in cpu_only.values())


def _robot_scan(coverage_deg=360.0, n_views=30):
    """Per-view poses that are not a circle: each view tilted about x by its own angle and raised
    or lowered by up to 14 mm (more than the 10.8 mm half-height of the detector at the
    isocentre), so the rows a slab needs differ from view to view and some views miss the top
    or bottom slab altogether."""
    import phantoms

    angles = np.radians(np.linspace(0, coverage_deg, n_views, endpoint=coverage_deg < 360))
    base = circular_geometry(angles, 300.0, 500.0, (1.5, 1.5), (24, 24))
    tilt = np.radians(4.0) * np.cos(3 * angles)
    c, s = np.cos(tilt), np.sin(tilt)
    R = np.zeros((n_views, 3, 3))
    R[:, 0, 0] = 1
    R[:, 1, 1], R[:, 1, 2], R[:, 2, 1], R[:, 2, 2] = c, -s, s, c
    lift = np.zeros((n_views, 3))
    lift[:, 2] = 14.0 * np.sin(2 * angles)

    def turn(x):
        return np.einsum("nij,nj->ni", R, x)

    geometry = base.with_poses(source=turn(base.source) + lift, detector=turn(base.detector) + lift,
                               u=turn(base.u), v=turn(base.v))
    grid = VolumeGrid((20, 16, 16), 1.0)
    projections = phantoms.shepp_logan_3d(fov_mm=16).line_integrals(geometry, device="cpu")
    return projections, geometry, grid


def _needed_rows(geometry, grid, z0, z1):
    """Per view, the detector rows the backprojector's bilinear interpolation touches for the
    voxel centres of planes z0:z1 (every voxel projected, not the corners): a boolean (n, nv)."""
    x, y, z = grid.axes_mm()
    Z, Y, X = np.meshgrid(z[z0:z1], y, x, indexing="ij")
    points = np.stack([X.ravel(), Y.ravel(), Z.ravel(), np.ones(X.size)])
    p = geometry.to_matrices() @ points  # (n, 3, voxels)
    j = np.floor(p[:, 1] / p[:, 2]).astype(int)
    needed = np.zeros((geometry.n_views, geometry.nv + 2), dtype=bool)
    for lower in (j, j + 1):  # the two rows interpolated between, views x voxels at once
        rows = np.clip(lower, -1, geometry.nv) + 1
        np.put_along_axis(needed, rows, True, axis=1)
    return needed[:, 1:-1]


def _read_logger(log_dir):
    """A worker plugin that logs every read of projections from a file, at the library calls
    (os.preadv for raw files; h5py.Dataset.read_direct and __getitem__, with the selection's
    bounds and size as HDF5 computes them), with the key of the task running (one thread)."""
    from distributed import WorkerPlugin

    class ReadLogger(WorkerPlugin):  # defined here so that it travels by value to the workers
        name = "cbct-test-read-logger"

        def setup(self, worker):
            import json

            import h5py
            from h5py._hl.selections import select

            self.key = None
            self.saved = (os.preadv, h5py.Dataset.read_direct, h5py.Dataset.__getitem__)
            real_preadv, real_read_direct, real_getitem = self.saved
            log = os.path.join(log_dir, f"{os.getpid()}.jsonl")
            plugin = self

            def record(**entry):
                with open(log, "a") as fh:
                    fh.write(json.dumps({"key": str(plugin.key), **entry}) + "\n")

            def preadv(fd, buffers, offset, *rest):
                got = real_preadv(fd, buffers, offset, *rest)
                record(file=os.readlink(f"/proc/self/fd/{fd}"), offset=int(offset), bytes=int(got))
                return got

            def h5_record(d, selection):
                if not isinstance(selection, tuple):
                    selection = (selection,)
                sel = select(d.shape, selection, d)
                lo, hi = sel.id.get_select_bounds()
                record(file=d.file.filename, dataset=d.name, lo=list(lo), hi=list(hi),
                       bytes=int(sel.nselect) * d.dtype.itemsize)

            def read_direct(d, dest, source_sel=None, dest_sel=None):
                h5_record(d, Ellipsis if source_sel is None else source_sel)
                return real_read_direct(d, dest, source_sel, dest_sel)

            def getitem(d, args, *rest):
                h5_record(d, args)
                return real_getitem(d, args, *rest)

            os.preadv, h5py.Dataset.read_direct, h5py.Dataset.__getitem__ = preadv, read_direct, getitem

        def transition(self, key, start, finish, **kwargs):
            if finish == "executing":
                self.key = key

        def teardown(self, worker):
            import h5py

            os.preadv, h5py.Dataset.read_direct, h5py.Dataset.__getitem__ = self.saved

    return ReadLogger()


def _reads_by_slab(log_dir, path, shape):
    """{(z0, z1): {view: set of rows}} and {(z0, z1): bytes} of the logged reads of ``path``."""
    n, nv, nu = shape
    rows, volume = {}, {}
    for name in os.listdir(log_dir):
        for line in open(os.path.join(log_dir, name)):
            entry = json.loads(line)
            if os.path.realpath(entry["file"]) != os.path.realpath(path) or entry.get("dataset", "/projections") != "/projections":
                continue
            z0, z1 = (int(x) for x in entry["key"].split("-")[-3:-1])
            if "offset" in entry:  # raw: a byte range of the (n, nv, nu) float32 file
                first, count = entry["offset"] // 4, entry["bytes"] // 4
                assert first % nu == 0 and count % nu == 0  # whole rows
                flat_rows = range(first // nu, (first + count) // nu)
                views_rows = [(r // nv, r % nv) for r in flat_rows]
            else:
                (k0, j0, i0), (k1, j1, i1) = entry["lo"], entry["hi"]
                assert (i0, i1) == (0, nu - 1) and entry["bytes"] == 4 * (k1 - k0 + 1) * (j1 - j0 + 1) * nu
                views_rows = [(k, j) for k in range(k0, k1 + 1) for j in range(j0, j1 + 1)]
            slab = rows.setdefault((z0, z1), {})
            for k, j in views_rows:
                assert j not in slab.setdefault(k, set()), f"slab {z0}:{z1} read row {j} of view {k} twice"
                slab[k].add(j)
            volume[(z0, z1)] = volume.get((z0, z1), 0) + entry["bytes"]
    return rows, volume


def test_fdk_on_cluster_reads_only_each_slabs_views_and_rows(client, tmp_path):
    """Per-view poses (tilted, raised and lowered): the slab workers' reads, logged at os.preadv
    (raw) and h5py (HDF5) on the workers, cover every row the slab's voxels interpolate from in
    every view that sees them, skip views that do not, stay within a few rows of that need and
    add up to less than the stack; the volume equals cbct.fdk's."""
    projections, geometry, grid = _robot_scan()
    reference = fdk(projections, geometry, grid, device="cpu")
    shape = projections.shape
    io.write_projections(tmp_path / "p.raw", projections, geometry)
    io.write_projections(tmp_path / "p.h5", projections, geometry)
    for name in ("p.raw", "p.h5"):
        log_dir = tmp_path / f"log-{name}"
        log_dir.mkdir()
        client.register_plugin(_read_logger(str(log_dir)))
        try:
            info = fdk_on_cluster(client, str(tmp_path / name), geometry, grid, tmp_path / f"v-{name}.h5",
                                  slab_planes=5, device="cpu")
        finally:
            client.unregister_worker_plugin("cbct-test-read-logger")
        np.testing.assert_allclose(io.read_volume(tmp_path / f"v-{name}.h5")[0], reference, rtol=0,
                                   atol=1e-5 * np.abs(reference).max(), err_msg=name)
        rows, volume = _reads_by_slab(str(log_dir), str(tmp_path / name), shape)
        assert sorted(rows) == [(0, 5), (5, 10), (10, 15), (15, 20)], name
        whole = projections.nbytes
        for (z0, z1), read in rows.items():
            needed = _needed_rows(geometry, grid, z0, z1)
            seeing = np.flatnonzero(needed.any(axis=1))
            assert set(read) >= set(seeing.tolist()), f"{name} slab {z0}:{z1}: a view it needs was not read"
            for k in seeing:
                assert set(np.flatnonzero(needed[k])) <= read[k], f"{name} slab {z0}:{z1} view {k}: rows missing"
            # every view read the same number of rows: the tallest need plus the margins (2 rows and one
            # voxel, under 2 rows here, either side, and rounding)
            heights = {len(r) for r in read.values()}
            assert len(heights) == 1 and heights.pop() <= needed.sum(axis=1).max() + 9, (name, z0, heights)
            assert volume[(z0, z1)] == sum(4 * len(r) * geometry.nu for r in read.values())
            assert volume[(z0, z1)] < whole, (name, z0, volume[(z0, z1)], whole)
        # the outer slabs skip the views raised or lowered away from them; bands move with the pose
        assert len(rows[(0, 5)]) < geometry.n_views and len(rows[(15, 20)]) < geometry.n_views
        assert len({min(r) for r in rows[(5, 10)].values()}) > 3
        assert info["bytes_read"] == sum(volume.values()) < len(rows) * whole  # each slab reading the stack: 4x


def test_fdk_on_cluster_short_scan_with_skipped_views_equals_fdk(client, tmp_path):
    """A short scan (220 degrees) of the same per-view poses from an in-memory array: the slabs
    get only their views' rows, Parker's weights and the angular shares stay the whole scan's."""
    projections, geometry, grid = _robot_scan(coverage_deg=220.0, n_views=24)
    reference = fdk(projections, geometry, grid, device="cpu")
    info = fdk_on_cluster(client, projections, geometry, grid, tmp_path / "s.h5", slab_planes=5, device="cpu")
    assert min(views for _, _, views, _ in info["slabs"]) < geometry.n_views  # some views skipped
    np.testing.assert_allclose(io.read_volume(tmp_path / "s.h5")[0], reference, rtol=0,
                               atol=1e-5 * np.abs(reference).max())


def test_read_view_rows_reads_the_requested_rows_of_each_format(tmp_path):
    from cbct.distributed import read_view_rows

    projections, geometry, _ = _scan(n_views=7)
    views, starts, height = np.array([6, 0, 3]), np.array([5, 0, 14]), 10
    expected = projections[views[:, None], starts[:, None] + np.arange(height)]
    for name in ("p.raw", "p.h5", "p.tif"):
        io.write_projections(tmp_path / name, projections, geometry)
        got = read_view_rows(str(tmp_path / name), projections.shape, views, starts, height)
        assert got.dtype == np.float32 and got.shape == (3, height, geometry.nu)
        np.testing.assert_array_equal(got, expected, err_msg=name)
    with pytest.raises(ValueError, match="rows outside"):
        read_view_rows(str(tmp_path / "p.raw"), projections.shape, views, starts + 1, 24)


def test_worker_killed_while_writing_a_slab_loses_and_duplicates_nothing(client, tmp_path):
    """A worker dies halfway through writing a slab's file (its data written into the
    temporary, the file neither closed nor renamed): Dask runs that slab again on the other
    worker, the output equals cbct.fdk, the slab folder holds each slab file once and no
    temporary, and the progress counts each slab once."""
    from distributed import WorkerPlugin

    projections, geometry, grid = _scan()
    reference = fdk(projections, geometry, grid, device="cpu")
    io.write_projections(tmp_path / "p.h5", projections, geometry)
    marker = str(tmp_path / "killed")
    slab_folder = str(tmp_path / "v.h5.slabs")

    def make_plugin():
        class KillWhileWriting(WorkerPlugin):  # defined here so that it travels by value to the workers
            name = "cbct-test-kill-while-writing"

            def setup(self, worker):
                import h5py

                self.saved = real_setitem = h5py.Dataset.__setitem__

                def setitem(d, key, value):
                    real_setitem(d, key, value)
                    name = os.path.basename(d.file.filename)
                    if os.path.dirname(os.path.abspath(d.file.filename)) != slab_folder or ".cbct-tmp-" not in name:
                        return
                    try:
                        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                    except FileExistsError:
                        return
                    with open(marker, "w") as fh:
                        fh.write(name)
                    d.file.flush()  # the slab's planes are in the temporary; then the process dies
                    os.kill(os.getpid(), 9)

                h5py.Dataset.__setitem__ = setitem

            def teardown(self, worker):
                import h5py

                h5py.Dataset.__setitem__ = self.saved

        return KillWhileWriting()

    client.register_plugin(make_plugin())
    seen = []
    try:
        info = fdk_on_cluster(client, str(tmp_path / "p.h5"), geometry, grid, tmp_path / "v.h5", slab_planes=6,
                              device="cpu", progress=lambda done, total: seen.append((done, total)))
    finally:
        client.unregister_worker_plugin("cbct-test-kill-while-writing")
    killed = open(marker).read()
    assert killed.startswith(".z") and ".cbct-tmp-" in killed  # a worker did die writing a slab's temporary
    assert [s[:2] for s in info["slabs"]] == [(0, 6), (6, 12), (12, 18), (18, 20)]
    assert sorted(os.listdir(slab_folder)) == ["z00000-00005.h5", "z00006-00011.h5", "z00012-00017.h5",
                                               "z00018-00019.h5"]  # once each, no temporary
    assert seen[-1] == (4, 4) and [d for d, _ in seen] == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(io.read_volume(tmp_path / "v.h5")[0], reference, rtol=0,
                               atol=1e-5 * np.abs(reference).max())
    client.wait_for_workers(2, timeout=60)  # the nanny restarted the killed worker


def test_fdk_on_cluster_on_cuda_equals_fdk(tmp_path):
    """The slab workers' device path (rows filtered on the GPU, views subset): one local worker
    on the GPU against cbct.fdk on the GPU, per-view poses."""
    from cbct.device import cuda_available

    if not cuda_available():
        pytest.skip("no CUDA GPU: the CPU path is tested above")
    projections, geometry, grid = _robot_scan()
    reference = fdk(projections, geometry, grid, device="cuda")
    io.write_projections(tmp_path / "p.raw", projections, geometry)
    with cluster_client("local:1", device="cuda") as cuda_client:
        info = fdk_on_cluster(cuda_client, str(tmp_path / "p.raw"), geometry, grid, tmp_path / "v.h5", slab_planes=5,
                              device="cuda")
    assert min(views for _, _, views, _ in info["slabs"]) < geometry.n_views
    np.testing.assert_allclose(io.read_volume(tmp_path / "v.h5")[0], reference, rtol=0,
                               atol=1e-5 * np.abs(reference).max())
