"""Capture-session speed on the simulated dome: per-frame host overhead and wall time against the camera-bound
minimum, for the fast and the realistic (DSLR) camera profiles.

Host overhead per frame = from the moment both the controller's FRAME event and the camera's file are in, to the
decision sent back (NEXT). The download, atomic store and journal follow NEXT, beside the next frame's release and
exposure (their time is printed too); decoding and verification run in a worker thread beside the capture. Each
profile runs with its camera's cycle known (CapturePolicy.camera_cycle_s), as the daemon's config would give it;
the fast profile three times (the median run printed, the spread of the ratio beside it).
Per profile, also where a frame's cycle goes and the session's fixed costs (_where), and from the simulator's trace
the gap between the camera being ready and the next release (_link_path).
The camera-bound minimum = exposures x (shutter lag + exposure + transfer) of the profile, the exposures being the
64 frames and the check shots (the first lamp fired again every 16 frames: 4 more); the figure against the
64 frames alone, and a session without check shots, are printed too.
Also the verifier's own cost per frame (it runs in a worker thread beside the capture, so it limits the session
only when it is slower than the camera), for both registration methods, on frames of the largest size registration
works at (512 wide; larger frames are binned down to it first); and the verification worker's steps for a frame
of a 24 MP camera (store, decode, verify, linear copy), one after the other, then the rate at which the capture
engine's own threads get through such frames, their stages side by side.
Last line: session frames=64 wall_s=W min_s=M ratio=R overhead_ms_median=O (the DSLR profile).
"""
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import serial
from dome import stack as st
from dome.blas import one_blas_thread
from dome.capture import CaptureEngine, CapturePolicy
from dome.capture.items import Pending
from dome.controller import FrameResult
from dome.ports import BAUD
from dome.protocol import Link
from dome.session import Session
from dome.sim import DomeSim, synth
from dome.verify import Verifier, VerifyConfig

PROFILES = {"fast": (5000 + 20000 + 30000) / 1e6, "dslr": (60000 + 8000 + 600000) / 1e6}  # s per frame


def run(profile: str, stack, workdir: Path, **policy):
    policy.setdefault("camera_cycle_s", PROFILES[profile])  # as the daemon's config would say for this camera
    dirs = {im.lamp: stack.lamp(im.lamp).direction for im in stack.images}
    session = Session.create(workdir / profile, object_name=f"bench-{profile}", lamps=stack.lamp_indices,
                             light_dirs=dirs)
    with DomeSim(camera=profile) as sim:
        # (the stack decoded before the start: the simulated camera runs in this process, and decoding it during
        # the session took the GIL from the host's threads)
        with Link(serial.Serial(sim.port, BAUD, timeout=0.05)) as link, \
                sim.simulated_camera(stack, preload=True) as cam:
            engine = CaptureEngine(link, cam, session, CapturePolicy(**policy))
            t0 = time.monotonic()
            state = engine.run()
            wall = time.monotonic() - t0
        trace = sim.trace()
    if state != "done":
        sys.exit(f"{profile}: the session ended {state}: {session.manifest['reason']}")
    overhead = [1000 * (t["decided"] - max(t["event"], t["file"])) for t in engine.timings]
    n = len(engine.timings)
    exposures = n + len(session.check_shots)
    minimum = exposures * PROFILES[profile]
    return (n, exposures, wall, minimum, statistics.median(overhead), max(overhead),
            _where(engine.timings, t0, wall) + _link_path(trace))


def _where(timings: list[dict], t0: float, wall: float) -> str:
    """Where a frame's cycle goes, medians over the session's frames (host clock, ms): from the frame event to the
    camera's file, the host's work on it (download, store, journal: the overhead above), from that decision to the
    next frame's event (NEXT over the link, release, shutter lag, fire, confirm); and the fixed costs: from the
    start to the first frame event (preparing, loading the sequence, the first shutter lag) and after the last
    decision (the last verification, exports)."""
    T = sorted(timings, key=lambda t: t["event"])
    med = lambda xs: statistics.median(xs) if xs else float("nan")  # noqa: E731
    to_file = med([1000 * (t["file"] - t["event"]) for t in T])
    host = med([1000 * (t["decided"] - max(t["event"], t["file"])) for t in T])
    store = med([1000 * (t["stored"] - t["decided"]) for t in T if "stored" in t])
    to_next = med([1000 * (b["event"] - a["decided"]) for a, b in zip(T, T[1:]) if b["event"] > a["decided"]])
    return (f"per frame: event -> file {to_file:.1f} ms, host {host:.1f} ms, decision -> next event {to_next:.1f} ms "
            f"(download and store after the decision {store:.1f} ms); "
            f"start -> first event {1000 * (T[0]['event'] - t0):.0f} ms, last decision -> end "
            f"{1000 * (t0 + wall - T[-1]['decided']):.0f} ms")


def _link_path(trace: list[dict]) -> str:
    """The gap between the camera being ready again and the next release, from the simulator's trace (simulated
    time, medians over the frames): camera ready -> the host's NEXT reaching the controller's UART (the simulated
    camera's delivery of the file to the host, the host's decision, the pty), then NEXT in -> release (the 8 bytes
    of the frame at 500 kbaud, 0.16 ms, and the firmware's reaction)."""
    ready_to_next, next_to_release, ready, next_in = [], [], None, None
    for e in trace:
        if e["ev"] == "camera_ready":
            ready = e["t_us"]
        elif e["ev"] == "next_in":
            next_in = e["t_us"]          # (a NEXT that leads to no release, e.g. the last, is overtaken or left)
        elif e["ev"] == "release" and next_in is not None:
            next_to_release.append((e["t_us"] - next_in) / 1000)
            if ready is not None and ready <= next_in:
                ready_to_next.append((next_in - ready) / 1000)
            ready = next_in = None
    if not next_to_release:
        return ""
    return (f"; camera ready -> NEXT in {statistics.median(ready_to_next):.2f} ms, NEXT in -> release "
            f"{statistics.median(next_to_release):.2f} ms (simulated time)")


def verify_cost(stack, method: str) -> tuple[float, float]:
    """(median, max) CPU milliseconds of Verifier.check per frame over the stack, in capture order."""
    v = Verifier(config=VerifyConfig(registration_method=method))
    costs = []
    for i, im in enumerate(stack.images):
        img = stack.read(i)
        t0 = time.process_time()
        v.check(im.lamp, stack.lamp(im.lamp).direction, img)
        costs.append(1000 * (time.process_time() - t0))
    return statistics.median(costs), max(costs)


def large_frames(stack, workdir: Path, frames: int = 12, shape: tuple[int, int] = (4000, 6000)) -> list[bytes]:
    """The first `frames` frames of `stack` as a 24 MP camera delivers them: each pixel repeated to `shape`,
    encoded as 8-bit JPEG (the files' bytes)."""
    files = []
    for i in range(frames):
        img = stack.read(i)
        f = -(-shape[1] // img.shape[1])
        big = np.repeat(np.repeat(img, f, axis=0), f, axis=1)[:shape[0], :shape[1]]
        jpeg = workdir / "large.jpg"
        st.write_image(jpeg, st.linear_to_srgb(big), "uint8", {"Compression": "jpeg:95"})
        files.append(jpeg.read_bytes())
    return files


def _large_session(stack, workdir: Path, name: str) -> Session:
    dirs = {im.lamp: stack.lamp(im.lamp).direction for im in stack.images}
    return Session.create(workdir / name, object_name=f"bench-{name}", lamps=stack.lamp_indices, light_dirs=dirs)


def large_frame_cost(stack, files: list[bytes], workdir: Path) -> dict:
    """Median wall milliseconds of the verification worker's steps for each of `files` (large_frames), one after
    the other: store the original, decode it, verify it, write its linear copy and journal it (Session.add_frame)."""
    session = _large_session(stack, workdir, "large")
    verifier = Verifier(config=VerifyConfig())
    steps = {"store": [], "decode": [], "verify": [], "linear copy": []}
    for im, data in zip(stack.images, files):
        t0 = time.perf_counter()
        stored = session.store_original(im.lamp, data, ".jpg")
        t1 = time.perf_counter()
        frame = st.read_image(session.root / stored)
        t2 = time.perf_counter()
        check = verifier.check(im.lamp, stack.lamp(im.lamp).direction, frame)
        t3 = time.perf_counter()
        session.add_frame(lamp=im.lamp, stored=stored, linear=frame, status="ok", attempt=0, timestamps_us={},
                          verification=check.as_dict())
        t4 = time.perf_counter()
        for name, a, b in zip(steps, (t0, t1, t2, t3), (t1, t2, t3, t4)):
            steps[name].append(1000 * (b - a))
        del frame
    return {name: statistics.median(v) for name, v in steps.items()}


class _FilesInMemory:
    """What the capture engine downloads from: the camera's files, already in memory (download is all it calls
    once a file is announced)."""

    def __init__(self, files: dict[str, bytes]):
        self.files = files

    def download(self, folder: str, name: str) -> bytes:
        return self.files[name]


def large_frame_pipeline(stack, files: list[bytes], workdir: Path) -> tuple[float, float]:
    """The capture engine's own store and worker threads (store, then "verify", then "record") on `files` handed
    to them all at once, as a camera announces them: wall milliseconds per frame from the first hand-over to the
    last frame recorded, and between one frame's verdict and the next's once the stages all have work (the rate
    the worker keeps up with, its stages side by side)."""
    session = _large_session(stack, workdir, "pipeline")
    names = {f"IMG_{i:04d}.JPG": data for i, data in enumerate(files)}
    verdicts = []
    engine = CaptureEngine(None, _FilesInMemory(names), session, CapturePolicy(),
                           on_event=lambda e: verdicts.append(time.perf_counter()) if e["ev"] == "frame_verified"
                           else None)
    with one_blas_thread():     # (as CaptureEngine.run holds it)
        t0 = time.perf_counter()
        for i, (im, name) in enumerate(zip(stack.images, names)):
            r = FrameResult(frame=i, lamp=im.lamp, status="OK", attempt=0, t_release=0, t_xsync=0, t_fire=0,
                            t_confirm=0, pulse_us=0, xsync_count=1)
            engine._pending = Pending("frame", r, "/DCIM", name, shots=1)
            engine._store_pending()
        engine._frames_verified()
        wall = time.perf_counter() - t0
    if len(session.frames) != len(files) or engine.trust.stop_reason:
        sys.exit(f"the worker recorded {len(session.frames)} of {len(files)} large frames: {engine.trust.stop_reason}")
    return 1000 * wall / len(files), 1000 * statistics.median(np.diff(verdicts[1:]))


def main():
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        stack = synth.generate(tmp / "stack", synth.Scene(camera=synth.CameraModel(320, 240)))
        wide = synth.generate(tmp / "wide", synth.Scene(camera=synth.CameraModel(512, 384)))
        for method in ("nearest-lamp", "lighting-model"):
            med, worst = verify_cost(wide, method)
            print(f"verify {method}: {med:.0f} ms per frame median, {worst:.0f} ms max (512x384 frames)", flush=True)
        files = large_frames(wide, tmp)
        cost = large_frame_cost(wide, files, tmp)
        overall, rate = large_frame_pipeline(wide, files, tmp)
        print("verification worker per frame at 6000x4000 (24 MP JPEG), median ms: "
              + ", ".join(f"{k} {v:.0f}" for k, v in cost.items()) + f"; total {sum(cost.values()):.0f} "
              f"one after the other; the capture engine's threads, stages side by side: {overall:.0f} a frame "
              f"over {len(files)} frames, {rate:.0f} between verdicts (median) "
              f"(the dslr profile's frame is {1000 * PROFILES['dslr']:.0f} ms)", flush=True)
        del files
        lines = []
        n, exposures, wall, minimum, med, worst, _ = run("dslr", stack, tmp / "plain", check_shot_every=0)
        print(f"dslr without check shots: {n} frames in {wall:.2f} s, camera-bound minimum {minimum:.2f} s, "
              f"ratio {wall / minimum:.3f}; host overhead per frame median {med:.2f} ms", flush=True)
        for profile in ("fast", "dslr"):
            # The fast camera's session is short (4 s) and swings with the machine's load: three runs, the median
            # printed in full, the spread beside it.
            runs = [run(profile, stack, tmp / f"{profile}{i}") for i in range(3 if profile == "fast" else 1)]
            runs.sort(key=lambda r: r[2])
            n, exposures, wall, minimum, med, worst, where = runs[len(runs) // 2]
            spread = (f" (of {len(runs)} runs: {runs[0][2] / minimum:.3f}-{runs[-1][2] / minimum:.3f})"
                      if len(runs) > 1 else "")
            print(f"{profile:>4}: {n} frames and {exposures - n} check shots in {wall:.2f} s, camera-bound minimum "
                  f"{minimum:.2f} s, ratio {wall / minimum:.3f}{spread} ({wall / (minimum * n / exposures):.3f} "
                  f"against the {n} frames alone); host overhead per frame median {med:.2f} ms, max {worst:.2f} ms "
                  f"(320x240 frames)\n      {where}", flush=True)
            lines.append(f"session frames={n} wall_s={wall:.2f} min_s={minimum:.2f} ratio={wall / minimum:.3f} "
                         f"overhead_ms_median={med:.2f}")
        print(lines[-1])


if __name__ == "__main__":
    main()
