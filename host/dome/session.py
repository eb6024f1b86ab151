"""Capture sessions on disk: one folder per session, an append-only journal, atomic files, resumable.

Layout of a session folder:

    session.json        manifest (schema dome-session/1), rewritten atomically; derivable from the journal
    journal.jsonl       append-only, one JSON object per line, fsync'd: the record of truth
    original/           images exactly as the camera delivered them (lampNN.<ext>)
    linear/             16-bit linear TIFF copies for processing (lampNN.tif, uncompressed: see add_frame)
    check/              check shots: the first lamp fired again every so many frames (checkNN-lampKK.<ext>),
                        compared with its frame to catch camera motion (checkshot.check_repeat)
    original/lampNN-short.<ext>  a clipped frame's bracket, its lamp fired again at a shorter pulse ([capture] hdr)
    original/ambient-start.<ext>, ambient-end.<ext>   frames with no lamp fired, at the session's start and end: the
                        room's light ([capture] ambient_frames), with their linear copies in linear/; stack.json
                        subtracts it from each frame, interpolated between the two by the frame's time
    hdr/lampNN.exr      the lamp's long and short frames merged (hdr.merge), in the short frame's units; stack.json
                        lists it instead of the linear copy, with the measured ratio as its exposure
    stack.json          the stack manifest over linear/ (docs/stack-format.md), for fitting
    export/dirs.lp      RTIBuilder/relight light directions
    export/lights.dome  relight's dome file: lamp positions (mm, relight's frame), their output when measured

A frame counts as done when its journal line is written, and that happens only after both of its files are in place
under their final names (temp file, fsync, rename, fsync of the folder). So `kill -9` at any moment leaves every
completed frame intact and no half-written file under a final name; re-opening the folder replays the journal,
checks each file's sha256, and knows where to resume.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import hdr
from . import stack as st
from .atomic import atomic_write_bytes, atomic_write_json, fsync_dir, json_default
from .ownership import OwnedElsewhere, OwnerLock, held_by
from .lightfiles import dome_json, lp_text

SCHEMA = "dome-session/1"
STATES = ("idle", "preparing", "capturing", "verifying", "fitting", "calibrating", "done", "failed", "aborted", "needs_attention")
ACTIVE_STATES = ("preparing", "capturing", "verifying", "fitting", "calibrating")  # only while a process owns it
LOCK_FILE = ".lock"        # held (flock) by the process that captures, fits or calibrates the session
LEFTOVERS = (".*.part*", ".*.tmp*")   # temp files a crash left (atomic.temp_path; .tmp: older versions')


class SessionError(RuntimeError):
    pass


class SessionBusy(SessionError):
    """The session is owned by another process (it is capturing, fitting or calibrating it)."""


def slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "-", text.strip()).strip("-")
    return s[:60] or "object"


@dataclass
class FrameRecord:
    lamp: int
    file: str                 # original/…
    linear: str               # linear/…
    sha256: str
    linear_sha256: str
    status: str               # the controller's frame status ("OK", …)
    attempt: int
    timestamps_us: dict       # t_release, t_xsync, t_fire, t_confirm, pulse_us
    verification: dict        # dome.verify.FrameCheck.as_dict()

    @property
    def ok(self) -> bool:
        return self.status == "OK" and self.verification.get("status") == "ok"


def clipped_words(v: dict) -> str:
    """What a clipped frame's verification says: its share clipped and where."""
    box = v.get("clipped_box")
    where = f" within x {box[0]}-{box[2]}, y {box[1]}-{box[3]} px" if box else ""
    return f"kept, clipped: {100 * v.get('saturated', 0):.1f} % of the pixels at full scale{where}"


@dataclass
class AmbientRecord:
    """A frame of the room's light: no lamp fired (SEQ_AMBIENT), at the session's start or end."""
    which: str                # "start" or "end"
    file: str                 # original/ambient-<which>.<ext>
    sha256: str
    linear: str               # linear/ambient-<which>.tif
    linear_sha256: str
    wall_s: float             # when it was exposed (seconds since the epoch)
    mean: float               # its mean linear value
    timestamps_us: dict


@dataclass
class BracketRecord:
    """A lamp's bracket: its frame shot again at a shorter pulse and merged with it (hdr.py)."""
    lamp: int
    file: str                 # original/lampNN-short.<ext>
    sha256: str
    merged: str               # hdr/lampNN.exr
    merged_sha256: str
    pulse_us: int             # the bracket's pulse
    long_pulse_us: int        # its frame's
    ratio: float              # the frame's light over the bracket's, measured (hdr.Ratio)
    ratio_spread: float
    ratio_pixels: int
    replaced: float           # share of the pixels taken from the bracket
    still_clipped: float      # share clipped in both
    check: dict               # the bracket against its frame (checkshot.RepeatCheck.as_dict())
    timestamps_us: dict


def ambient_line(s: "Session") -> str:
    """The session's room light, for `dome verify`."""
    if not s.ambient:
        return "ambient: no ambient frame ([capture] ambient_frames off, or the session stopped before it)"
    share = s.manifest.get("ambient_share")
    level = f"{100 * share:.2f} % of a lamp's light" if share is not None else "not measured yet"
    frames = ", ".join(f"{w} mean {s.ambient[w].mean:.5f}" for w in ("start", "end") if w in s.ambient)
    done = ("subtracted from every frame" if share is not None and share >= s.AMBIENT_FLOOR else
            "below 0.1 %: not subtracted")
    return f"ambient: {level} ({frames}); {done}"


def bracket_words(b: BracketRecord) -> str:
    """What a lamp's bracket did, for the verification report."""
    still = f", {100 * b.still_clipped:.2f} % clipped in both" if b.still_clipped else ""
    return (f"bracketed at {b.pulse_us} us (its frame's light 1/{b.ratio:.2f}, measured): {100 * b.replaced:.2f} % "
            f"of the pixels from the bracket{still}; shift {b.check.get('shift_px')} px against the frame")


@dataclass
class Session:
    root: Path
    manifest: dict
    frames: dict[int, FrameRecord] = field(default_factory=dict)   # lamp -> latest record
    attempts: dict[int, int] = field(default_factory=dict)          # lamp -> shots taken (all attempts)
    check_shots: list[dict] = field(default_factory=list)           # journalled check shots, in order
    unchecked: list[int] = field(default_factory=list)              # lamps verified since the last good check shot
    brackets: dict[int, BracketRecord] = field(default_factory=dict)  # lamp -> its frame's bracket (HDR)
    ambient: dict[str, AmbientRecord] = field(default_factory=dict)   # "start", "end" -> the room's light
    _lock: OwnerLock | None = field(default=None, repr=False)
    _share: tuple = field(default=(None, None), repr=False)     # (what ambient_share was computed from, it)
    _claims: int = field(default=0, repr=False)

    # ------------------------------------------------------------------ creation and opening
    @classmethod
    def create(cls, sessions_dir: Path, *, object_name: str, lamps: list[int], light_dirs: dict[int, list],
               operator: str = "", notes: str = "", positions_mm: dict[int, list] | None = None,
               calibration_id: str | None = None, controller: dict | None = None, camera: dict | None = None,
               settings: dict | None = None, camera_model: dict | None = None,
               gains: dict[int, list] | None = None, own: bool = False, sid: str | None = None,
               beams: dict[int, list] | None = None) -> "Session":
        """A new session folder (named by free_id unless `sid` is given: one chosen, and recorded, before);
        own: claimed by this process from the start (release() when done with it)."""
        sessions_dir = Path(sessions_dir)
        root = sessions_dir / (sid or cls.free_id(sessions_dir, object_name))
        for sub in ("original", "linear", "export", "check"):   # (a chosen name's folder may be begun: a kill)
            (root / sub).mkdir(parents=True, exist_ok=sid is not None)
        s = cls(root=root, manifest={"id": root.name})
        if own:
            s.claim()        # (before the manifest: no reader sees it unowned and "interrupted")
        manifest = {"schema": SCHEMA, "id": root.name, "object": object_name, "operator": operator, "notes": notes,
                    "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "state": "preparing", "reason": "",
                    "lamps": list(lamps), "light_directions": {str(k): list(map(float, v)) for k, v in light_dirs.items()},
                    "lamp_positions_mm": ({str(k): list(map(float, v)) for k, v in positions_mm.items()}
                                          if positions_mm else None),
                    "lamp_gains": ({str(k): list(map(float, v)) for k, v in gains.items()} if gains else None),
                    "lamp_beams": {str(k): v for k, v in beams.items()} if beams else None,
                    "calibration_id": calibration_id, "controller": controller or {}, "camera": camera or {},
                    "settings": settings or {}, "camera_model": camera_model}
        s.manifest = manifest
        atomic_write_json(root / "session.json", manifest)
        s.journal("created", object=object_name, lamps=list(lamps))
        return s

    @staticmethod
    def free_id(sessions_dir: Path, object_name: str) -> str:
        """A folder name for a new session of `object_name`: the time and the object, made unique."""
        sessions_dir = Path(sessions_dir)
        sessions_dir.mkdir(parents=True, exist_ok=True)
        sid = time.strftime("%Y%m%d-%H%M%S") + "-" + slug(object_name)
        name, n = sid, 1
        while (sessions_dir / name).exists():
            n += 1
            name = f"{sid}-{n}"
        return name

    @classmethod
    def every(cls, sessions_dir: Path):
        """Every session in a folder, opened for reading (journal only, no re-hashing), in name order; a folder
        that cannot be read as a session is passed over."""
        for p in sorted(Path(sessions_dir).iterdir()):
            if (p / "session.json").exists():
                try:
                    yield cls.open(p, check_files=False)
                except SessionError:
                    continue

    @classmethod
    def newest(cls, sessions_dir: Path) -> "Session | None":
        """The newest session of a folder that can be read (names begin with their creation time: the last in name
        order), opened for reading; None when it holds none."""
        for p in sorted(Path(sessions_dir).iterdir(), reverse=True):
            if (p / "session.json").exists():
                try:
                    return cls.open(p, check_files=False)
                except SessionError:
                    continue
        return None

    @classmethod
    def open(cls, root: Path, check_files: bool = True) -> "Session":
        """Re-open a session folder: replay its journal and keep only frames whose files are intact.

        check_files=False skips re-hashing the images (for listings); resume and reports keep the check."""
        root = Path(root)
        try:
            manifest = json.loads((root / "session.json").read_text())
        except FileNotFoundError:
            raise SessionError(f"{root} is not a session folder (no session.json)") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise SessionError(f"{root}/session.json is damaged ({exc}): the frames beside it are "
                               "untouched; restore session.json from a backup") from None
        if not isinstance(manifest, dict):
            raise SessionError(f"{root}/session.json is not a session manifest")
        if manifest.get("schema") != SCHEMA:
            raise SessionError(f"{root}: schema {manifest.get('schema')!r}, this software reads {SCHEMA!r}")
        s = cls(root=root, manifest=manifest)
        for entry in s.read_journal():
            if entry.get("ev") == "frame":
                rec = FrameRecord(**{k: entry[k] for k in FrameRecord.__dataclass_fields__})
                s.frames[rec.lamp] = rec
                s.attempts[rec.lamp] = max(s.attempts.get(rec.lamp, 0), rec.attempt + 1)
                s.unchecked = [k for k in s.unchecked if k != rec.lamp] + ([rec.lamp] if rec.ok else [])
                s.brackets.pop(rec.lamp, None)      # (a bracket is of the frame it was merged with)
            elif entry.get("ev") == "ambient":
                a = AmbientRecord(**{k: entry[k] for k in AmbientRecord.__dataclass_fields__})
                s.ambient[a.which] = a
            elif entry.get("ev") == "bracket":
                b = BracketRecord(**{k: entry[k] for k in BracketRecord.__dataclass_fields__})
                s.brackets[b.lamp] = b
            elif entry.get("ev") == "check_shot":
                s.check_shots.append({k: v for k, v in entry.items() if k not in ("t", "ev")})
                if entry.get("status") == "ok":
                    s.unchecked = []
            elif entry.get("ev") == "state":
                s.manifest["state"], s.manifest["reason"] = entry["state"], entry.get("reason", "")
        for lamp, rec in list(s.frames.items()) if check_files else ():
            for name, digest in ((rec.file, rec.sha256), (rec.linear, rec.linear_sha256)):
                p = root / name
                if not p.exists() or st.sha256_file(p) != digest:
                    del s.frames[lamp]  # damaged or missing since: it will be shot again
                    break
        for which, a in list(s.ambient.items()) if check_files else ():
            if any(not (root / n).exists() or st.sha256_file(root / n) != d
                   for n, d in ((a.file, a.sha256), (a.linear, a.linear_sha256))):
                del s.ambient[which]    # shot again
        for lamp, b in list(s.brackets.items()) if check_files else ():
            if lamp not in s.frames or any(not (root / n).exists() or st.sha256_file(root / n) != d
                                           for n, d in ((b.file, b.sha256), (b.merged, b.merged_sha256))):
                del s.brackets[lamp]    # shot again if still due
        return s

    def read_journal(self) -> list[dict]:
        try:
            text = (self.root / "journal.jsonl").read_text()
        except FileNotFoundError:
            return []
        out = []
        for line in text.splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut off by a crash: everything before it stands
        return out

    # ------------------------------------------------------------------ ownership
    def claim(self):
        """Own the session (an exclusive lock, kept until release(); claims nest): only its owner captures, fits or
        calibrates it, and only the owner clears the temp files a crashed run left. Raises SessionBusy when another
        process owns it."""
        if self._claims == 0:
            lock = OwnerLock(self.root / LOCK_FILE)
            try:
                lock.acquire(f"session {self.id}")
            except OwnedElsewhere as exc:
                raise SessionBusy(f"{exc}: it is being captured or processed there; wait for it to finish (`dome "
                                  "sessions`), or stop that daemon first") from None
            self._lock = lock
            self._clear_leftovers()
        self._claims += 1

    def release(self):
        self._claims -= 1
        if self._claims == 0 and self._lock is not None:
            self._lock.release()
            self._lock = None

    @contextlib.contextmanager
    def claimed(self):
        self.claim()
        try:
            yield self
        finally:
            self.release()

    def owner(self) -> str | None:
        """Who owns the session now (another process, or this one), or None. Only looks."""
        return held_by(self.root / LOCK_FILE)

    def _clear_leftovers(self):
        """Temp files of atomic writes a killed run left (never a frame: a frame's files are renamed into place
        before it is journalled). Called by the owner only, before it writes anything."""
        exports = sorted(p.relative_to(self.root) for p in (self.root / "export").glob("*") if p.is_dir())
        for sub in ("", "original", "linear", "check", "export", *exports):      # (export/FORMAT: an RTI spool)
            for pattern in LEFTOVERS:
                for stray in (self.root / sub).glob(pattern):
                    stray.unlink(missing_ok=True)
        for old in self.root.glob(".incoming-*"):   # (empty folders earlier versions made)
            try:
                old.rmdir()
            except OSError:
                pass

    def shown_state(self) -> tuple[str, str]:
        """(state, reason) as a reader should see them: a session journalled as running whose owner has gone
        (its daemon was killed, or the machine went down) is "interrupted", and says how to go on."""
        state, reason = self.manifest["state"], self.manifest.get("reason", "")
        if state in ACTIVE_STATES and self._lock is None and self.owner() is None:
            return "interrupted", (f"stopped while {state} (its daemon was killed or the computer went down): "
                                   f"`dome resume {self.id}` finishes it; every frame stored is intact")
        return state, reason

    # ------------------------------------------------------------------ writing
    @property
    def id(self) -> str:
        return self.manifest["id"]

    @property
    def state(self) -> str:
        return self.manifest["state"]

    def journal(self, ev: str, **fields):
        line = json.dumps({"t": round(time.time(), 6), "ev": ev, **fields}, default=json_default) + "\n"
        with open(self.root / "journal.jsonl", "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def set_state(self, state: str, reason: str = ""):
        """Record a change of state. On a full or failing disk the state is still kept in memory (and reported
        by the caller); the journal then simply ends earlier, which `open` handles."""
        if state not in STATES:
            raise ValueError(f"unknown session state {state!r}")
        self.manifest["state"], self.manifest["reason"] = state, reason
        try:
            self.journal("state", state=state, reason=reason)
            self.save_manifest()
        except OSError:
            pass

    def save_manifest(self):
        self.manifest["frames"] = {str(k): vars(v) for k, v in sorted(self.frames.items())}
        self.manifest["check_shots"] = self.check_shots
        self.manifest["brackets"] = {str(k): vars(v) for k, v in sorted(self.brackets.items())}
        self.manifest["ambient"] = {k: vars(v) for k, v in self.ambient.items()}
        atomic_write_json(self.root / "session.json", self.manifest)

    def store_original(self, lamp: int, data: bytes, suffix: str) -> str:
        """Store the image as the camera delivered it (atomically) and journal that; returns its name."""
        name = f"original/lamp{lamp:02d}{suffix.lower()}"
        atomic_write_bytes(self.root / name, data)
        self.journal("stored", lamp=lamp, file=name)
        return name

    def add_frame(self, *, lamp: int, stored: str, linear: np.ndarray, status: str, attempt: int,
                  timestamps_us: dict, verification: dict) -> FrameRecord:
        """Add the linear 16-bit copy of a stored original and journal the frame: from then on it is done."""
        name = stored
        lin = f"linear/lamp{lamp:02d}.tif"
        # Uncompressed: OpenImageIO's default (zip) saved a fifth of the space on a camera's noisy 16-bit frames
        # but took 6x as long to write (25 ms for 320x240, beside a fast camera's 55 ms frame) and 14x as long to
        # read back, which the fit does for every frame (2.4 s of CPU per megapixel of 64 frames, zipped).
        st.write_image(self.root / lin, linear, "uint16", {"compression": "none"})
        fsync_dir(self.root / "linear")
        rec = FrameRecord(lamp=lamp, file=name, linear=lin, sha256=st.sha256_file(self.root / name),
                          linear_sha256=st.sha256_file(self.root / lin), status=status, attempt=attempt,
                          timestamps_us=timestamps_us, verification=verification)
        self.journal("frame", **vars(rec))
        self.frames[lamp] = rec
        self.brackets.pop(lamp, None)
        self.attempts[lamp] = max(self.attempts.get(lamp, 0), attempt + 1)
        return rec

    def store_ambient(self, which: str, data: bytes, suffix: str) -> str:
        """Store an ambient frame as the camera delivered it (atomically) and journal that; returns its name."""
        name = f"original/ambient-{which}{suffix.lower()}"
        atomic_write_bytes(self.root / name, data)
        self.journal("stored", file=name)
        return name

    def add_ambient(self, *, which: str, stored: str, linear: np.ndarray, wall_s: float,
                    timestamps_us: dict) -> AmbientRecord:
        """Add an ambient frame's linear copy and journal it."""
        lin = f"linear/ambient-{which}.tif"
        st.write_image(self.root / lin, linear, "uint16", {"compression": "none"})
        fsync_dir(self.root / "linear")
        rec = AmbientRecord(which=which, file=stored, sha256=st.sha256_file(self.root / stored), linear=lin,
                            linear_sha256=st.sha256_file(self.root / lin), wall_s=round(wall_s, 3),
                            mean=round(float(linear.mean()), 7), timestamps_us=timestamps_us)
        self.journal("ambient", **vars(rec))
        self.ambient[which] = rec
        return rec

    AMBIENT_FLOOR = 0.001      # room light below this share of a lamp's is not subtracted: it would add only noise

    def ambient_weights(self, wall_s: float | None) -> tuple | None:
        """A frame's weights of the ambient frames (in their order: start, end) at its time: the room's light
        interpolated linearly between them (held beyond them); one frame: all of it; None without ambient frames
        or with less room light than AMBIENT_FLOOR (ambient_share)."""
        frames = [self.ambient[w] for w in ("start", "end") if w in self.ambient]
        share = self.ambient_share()
        if not frames or share is None or share < self.AMBIENT_FLOOR:
            return None
        if len(frames) == 1:
            return (1.0,)
        if wall_s is None:
            return (0.5, 0.5)
        t0, t1 = frames[0].wall_s, frames[1].wall_s
        f = 0.5 if t1 <= t0 else min(1.0, max(0.0, (wall_s - t0) / (t1 - t0)))
        return (1.0 - f, f)

    def ambient_share(self) -> float | None:
        """The room's light over a lamp's, on what the lamps light: over the brighter half of the median lamp's
        frame (the verified frame of median mean light), the median of the ambient frames' light over the median
        of that frame's light less it (medians, per frame and channel: a dark frame's clipped read noise reads 0).
        None without an ambient frame or a verified frame. Computed once per session state (it reads three
        frames)."""
        key = (tuple(sorted(self.ambient)), len(self.frames))
        if self._share[0] == key:
            return self._share[1]
        ok = sorted((rec.verification.get("mean") or 0.0, k) for k, rec in self.frames.items() if rec.ok)
        share = None
        if self.ambient and ok:
            frame = st.read_image(self.root / self.frames[ok[len(ok) // 2][1]].linear).mean(axis=2)
            lit = frame >= np.median(frame)
            room = float(np.mean([np.median(st.read_image(self.root / a.linear)[lit], axis=0)
                                  for a in self.ambient.values()]))      # (each frame's and channel's own median)
            share = room / max(float(np.median(frame[lit])) - room, 1e-9)
        self._share = (key, share)
        return share

    def store_bracket(self, lamp: int, data: bytes, suffix: str) -> str:
        """Store a bracket as the camera delivered it (atomically) and journal that; returns its name."""
        name = f"original/lamp{lamp:02d}-short{suffix.lower()}"
        atomic_write_bytes(self.root / name, data)
        self.journal("stored", lamp=lamp, file=name)
        return name

    def add_bracket(self, *, lamp: int, file: str, merged: np.ndarray, **fields) -> BracketRecord:
        """Write the merged frame (half-float EXR: 11 bits of mantissa, finer than any frame's noise) and journal
        the bracket: from then on the lamp's stack image is the merged frame. fields: BracketRecord's others."""
        (self.root / "hdr").mkdir(exist_ok=True)
        name = f"hdr/lamp{lamp:02d}.exr"
        st.write_image(self.root / name, merged, "half", {"compression": "zip"})
        fsync_dir(self.root / "hdr")
        rec = BracketRecord(lamp=lamp, file=file, sha256=st.sha256_file(self.root / file), merged=name,
                            merged_sha256=st.sha256_file(self.root / name), **fields)
        self.journal("bracket", **vars(rec))
        self.brackets[lamp] = rec
        return rec

    def brackets_due(self, mode: str, clip_share: float, budget: float = 1.0) -> list[int]:
        """Lamps whose verified frame is to be bracketed and is not yet, in plan order: in "auto" those clipping
        more than clip_share of their pixels, the most clipped first, as long as the session's brackets stay
        within `budget` (a share of its lamps: hdr.to_bracket); in "always" and "ratios" (a white card's run:
        measured, not merged) all; in "off" none."""
        if mode == "off":
            return []
        todo = [k for k in self.manifest["lamps"] if k in self.frames and self.frames[k].ok and k not in self.brackets]
        if mode == "auto":
            shares = {k: self.frames[k].verification.get("saturated", 0.0) for k in todo}
            chosen = set(hdr.to_bracket(shares, clip_share,
                                        int(budget * len(self.manifest["lamps"]) + 1e-9) - len(self.brackets)))
            todo = [k for k in todo if k in chosen]
        return todo

    def store_check_shot(self, lamp: int, data: bytes, suffix: str) -> str:
        """Store a check shot as the camera delivered it (atomically) and journal that; returns its name."""
        (self.root / "check").mkdir(exist_ok=True)  # sessions from before check shots had no such folder
        name = f"check/check{len(self.check_shots) + 1:02d}-lamp{lamp:02d}{suffix.lower()}"
        atomic_write_bytes(self.root / name, data)
        self.journal("stored", lamp=lamp, file=name)
        return name

    def add_check_shot(self, *, file: str, after_frames: int, covers: list[int], timestamps_us: dict,
                       check: dict) -> dict:
        """Journal a check shot's result (checkshot.RepeatCheck.as_dict()); after_frames: the frames its sequence shot
        before it; covers: the lamps verified since the last good check shot, whose register it vouches for (none:
        the first of a resumed session, which reads the camera against the frames from before)."""
        rec = {"file": file, "sha256": st.sha256_file(self.root / file), "after_frames": after_frames,
               "covers": covers, "timestamps_us": timestamps_us, **check}
        self.journal("check_shot", **rec)
        self.check_shots.append(rec)
        return rec

    def invalidate(self, lamp: int, reason: str):
        """Mark a done frame failed after the fact (a later check shot found the camera had moved): journalled as
        a new record of the frame, so resume shoots it again; its files stay."""
        rec = self.frames[lamp]
        rec = FrameRecord(**{**vars(rec), "verification": {**rec.verification, "status": "failed", "reason": reason}})
        self.journal("frame", **vars(rec))
        self.frames[lamp] = rec

    # ------------------------------------------------------------------ reading
    def remaining(self) -> list[int]:
        """Lamps still to shoot, in plan order: never shot, or shot but failed."""
        return [k for k in self.manifest["lamps"] if k not in self.frames or not self.frames[k].ok]

    def light_direction(self, lamp: int) -> np.ndarray:
        return np.array(self.manifest["light_directions"][str(lamp)])

    def verification_report(self) -> list[dict]:
        out = []
        for k in self.manifest["lamps"]:
            rec = self.frames.get(k)
            if rec is None:
                out.append({"lamp": k, "status": "missing", "shift_px": None, "reason": "not captured"})
            else:
                v = dict(rec.verification)
                if v.get("status") == "ok" and v.get("note"):
                    v["reason"] = v["note"]
                if v.get("status") == "ok" and v.get("clipped"):
                    v["reason"] = "; ".join(filter(None, [v.get("reason"), clipped_words(v)]))
                elif v.get("shift_px") is None and v.get("status") == "ok":
                    v["reason"] = "registration not measured: no verified lamp within reach yet"
                b = self.brackets.get(k)
                if v.get("status") == "ok" and b is not None:
                    v["reason"] = "; ".join(filter(None, [v.get("reason"), bracket_words(b)]))
                if rec.status != "OK":
                    v["status"], v["reason"] = "failed", f"controller reported {rec.status}"
                out.append({"lamp": k, "status": v.get("status"), "shift_px": v.get("shift_px"),
                            "reason": v.get("reason", ""), "attempt": rec.attempt})
        return out

    def clipped_frames(self) -> list[dict]:
        """The verified frames flagged clipped and not bracketed: [{lamp, share, box}], in lamp order."""
        return [{"lamp": k, "share": rec.verification.get("saturated"), "box": rec.verification.get("clipped_box")}
                for k, rec in sorted(self.frames.items())
                if rec.ok and rec.verification.get("clipped") and k not in self.brackets]

    DIRS_LP, LIGHTS_DOME = "export/dirs.lp", "export/lights.dome"
    EXPORTS = (st.MANIFEST, DIRS_LP, LIGHTS_DOME)   # what write_exports writes

    def remove_exports(self):
        """Take the exports away again (written while a last check could still fail: a session that is not done
        has none)."""
        for name in self.EXPORTS:
            (self.root / name).unlink(missing_ok=True)

    def write_exports(self):
        """stack.json over linear/, export/dirs.lp and export/lights.dome, from the frames that passed."""
        good = [self.frames[k] for k in self.manifest["lamps"] if k in self.frames and self.frames[k].ok]
        positions = self.manifest.get("lamp_positions_mm") or {}
        gains = self.manifest.get("lamp_gains") or {}
        beams = self.manifest.get("lamp_beams") or {}
        lamps = [st.Lamp(index=r.lamp, direction=self.light_direction(r.lamp),
                         position_mm=np.array(positions[str(r.lamp)]) if str(r.lamp) in positions else None,
                         gain=tuple(gains[str(r.lamp)]) if str(r.lamp) in gains else None,
                         beam=beams.get(str(r.lamp)))
                 for r in good]
        # (a bracketed lamp: its merged frame, in its bracket's units, its room light taken out when merged; the
        # ratio brings it back to its frame's; every other frame has the room's light subtracted on reading)
        images = [st.StackImage(lamp=r.lamp, file=r.linear, sha256=r.linear_sha256,
                                ambient_weights=self.ambient_weights(r.timestamps_us.get("wall_s")))
                  if r.lamp not in self.brackets
                  else st.StackImage(lamp=r.lamp, file=self.brackets[r.lamp].merged,
                                     sha256=self.brackets[r.lamp].merged_sha256,
                                     exposure=1.0 / self.brackets[r.lamp].ratio)
                  for r in good]
        ambient = [st.StackImage(lamp=-1, file=a.linear, sha256=a.linear_sha256)
                   for a in (self.ambient[w] for w in ("start", "end") if w in self.ambient)]
        st.write_manifest(self.root, f"session {self.id}: {self.manifest['object']}", lamps, images,
                          encoding="linear", camera=self.manifest.get("camera_model"), ambient=ambient)
        atomic_write_bytes(self.root / self.DIRS_LP,
                           lp_text([(f"../{r.linear}", self.light_direction(r.lamp)) for r in good]).encode())
        if good and all(str(r.lamp) in positions for r in good):
            pos = [positions[str(r.lamp)] for r in good]
            text = dome_json(pos, camera=self.manifest.get("camera_model"),
                             gains=[gains.get(str(r.lamp)) for r in good] if gains else None,
                             label=f"{self.id} (calibration {self.manifest.get('calibration_id') or 'none'})",
                             notes=f"{self.manifest['object']}: lamps {lamp_ranges([r.lamp for r in good])}, "
                                   "in the order of export/dirs.lp")
            atomic_write_bytes(self.root / self.LIGHTS_DOME, text.encode())


def lamp_ranges(lamps: list[int]) -> str:
    """"3, 5-9, 12": a list of lamps for a message."""
    out, run = [], []
    for k in sorted(lamps):
        if run and k != run[-1] + 1:
            out.append(run)
            run = []
        run.append(k)
    out += [run] if run else []
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in out)
