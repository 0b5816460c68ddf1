"""What an acquisition writes besides its recording: live images, overview, animation, report.

One writer for the single-process session (``lscem acquire``) and the MPI one (rank 0 of
``mpiexec ... lscem acquire --mpi``)::

    OUT/recording.tif          the session's Recording (lscem.recording), never given up
    OUT/slices/acc-NNNN.png    the live image after NNNN slices, through the display window
                               (the pure image: what ``lscem render`` writes)
    OUT/slices/depth-NNNN.png  mip/minip/nearest: the same, depth-coded (lscem.pictures):
                               hue the tissue depth of each pixel's sample on one scale
                               (the session's planned depth), a colour bar below
    OUT/newest.png             the newest slice as acquired, through the display window
    OUT/side.png               x-z section (thin-slab MIP about the middle row), aspect-
                               correct, filling downwards slice by slice
    OUT/live.tif               --raw: the live image after every slice, float32 (Recording)
    OUT/overview.png           the latest oblique overview render (depth-coded where the
                               mode has a depth)
    OUT/accumulation.gif       the live images as an animation (the depth-coded ones where
                               there are)
    OUT/montage.png            the last live image, overview, newest slice and side view
                               side by side, captioned: the session at a glance
    OUT/session.json           the report (with the display window and what was lost)

Nothing is lost that was acquired.  When the disk fills, what is optional gives way, in
the order of :data:`OPTIONAL`: the raw live frames first, the montage last -- never the
recording.  Before each optional write :meth:`SessionOutputs.room`
checks that the free space left would still hold the rest of the recording (the slices
still to come) and the report (:data:`REPORT_RESERVE`); a write that fails anyway (ENOSPC
or another OSError) removes its temporary file and disables that output.  Every output
given up is listed in the report's ``lost`` with the reason, and the command exits
non-zero.  All files are written under temporary names and renamed into place
(lscem.outputs.atomic_write): a viewer never sees half a file, and none is left behind.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

import numpy as np

from .outputs import OutputError, atomic_write, check_writable_dir, display_u8, write_png_u8

__all__ = ["SessionOutputs", "REPORT_RESERVE", "RECORD_PAGE_OVERHEAD", "check_session_folder"]

#: Bytes kept free for the session report (it is written last).
REPORT_RESERVE = 1 << 20

#: Bytes the recording spends per slice besides the pixels (page, tags, description), an
#: upper bound the free-space checks count with.
RECORD_PAGE_OVERHEAD = 16384

#: The optional outputs, in the order they give way when the disk fills.
OPTIONAL = ("raw", "depth", "live", "newest", "side", "overview", "animation", "montage")

#: Half-thickness (µm) of the slab of rows the side view takes the maximum over: about one
#: basal cell, so the section shows cells rather than one noisy row.
SIDE_HALF_UM = 5.0


def check_session_folder(out, *, overwrite: bool) -> Path:
    """``--out``, checked before any work: a folder (or one to create) that can be
    written, without an earlier session's recording unless ``overwrite``.  Raises
    OutputError naming what is wrong."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: is a file, not a folder")
    check_writable_dir(out, f"--out {out}")
    rec = out / "recording.tif"
    if rec.exists() and not overwrite:
        raise OutputError(f"{rec} exists (an earlier session's recording); pass --overwrite "
                          f"to replace it or choose another --out")
    return out


class SessionOutputs:
    """The optional outputs of one session (module docstring).

    Parameters
    ----------
    out : path
        The session folder (checked with :func:`check_session_folder`).
    window : (lo, hi) or None
        The display window of the grey modes, fixed for the session (None: alpha).
    image_shape : tuple
        Shape of a live image ((H, W), or (H, W, 4) for alpha).
    slices : int
        Slices the session will acquire.
    slice_bytes : int
        Pixel bytes of one recorded slice (:data:`RECORD_PAGE_OVERHEAD` is added).
    recorded : callable
        Slices recorded so far (the free-space check keeps room for the rest).
    data_window : (lo, hi), optional
        The data's window (full scale of its bit depth) for the newest slice and the
        side view where ``window`` is None (alpha).
    geometry : lscem.view.RayGeometry, optional
        The live view's ray geometry (over the whole planned stack): with it the live
        image's depth map becomes tissue depth, and ``slices/depth-NNNN.png`` is written.
    """

    def __init__(self, out, *, window, image_shape, slices: int, slice_bytes: int,
                 recorded, mode: str, frame_ms: int = 120, overwrite: bool = False,
                 raw: bool = False, spacing=(1.0, 1.0, 1.0), step_um: float = 1.0,
                 geometry=None, data_window=None):
        self.out = Path(out)
        self.slices_dir = self.out / "slices"
        self.window = None if window is None else (float(window[0]), float(window[1]))
        self.mode = mode
        self.frame_ms = int(frame_ms)
        self.slices = int(slices)
        self.slice_bytes = int(slice_bytes) + RECORD_PAGE_OVERHEAD
        self.recorded = recorded
        self.image_shape = tuple(image_shape)
        self.frames: dict[int, np.ndarray] = {}       # nz -> 8-bit live picture
        self.coded: dict[int, np.ndarray] = {}        # nz -> depth-coded live picture
        # the session's voxel: the relay step in z, the imager's pixel in y and x
        self.spacing = (float(step_um), float(spacing[1]), float(spacing[2]))
        self.geometry = geometry
        # the slices' own pictures (newest, side): the display window; alpha has none,
        # so the data's full scale (lscem.outputs.default_window)
        self.grey = self.window or (None if data_window is None else
                                    (float(data_window[0]), float(data_window[1])))
        # one colour scale for the session: slice 0 .. the last planned slice, in µm
        self.z_range = (0.0, max(1e-6, (self.slices - 1) * float(step_um)))
        self.last: dict[str, np.ndarray] = {}         # newest picture of each output
        self.written: dict[str, object] = {}
        self.lost: list[dict] = []
        self.disabled: dict[str, str] = {}            # output -> why it gave way
        self.out.mkdir(parents=True, exist_ok=True)
        if overwrite and self.slices_dir.is_dir():
            for pattern in ("acc-*.png", "depth-*.png"):
                for old in self.slices_dir.glob(pattern):
                    old.unlink()
        # --raw: the live image after slice 1, 2, ... as float32 pages, in slice order
        # (coalesced renders leave gaps that the backfill fills; pages wait for them)
        self._raw = None
        self._raw_pending: dict[int, np.ndarray] = {}
        self._raw_next = 1
        self._raw_spec = (spacing, step_um, overwrite) if raw else None
        self.step_um = float(step_um)

    # ------------------------------------------------------------------ space
    def _reserve(self) -> int:
        left = max(0, self.slices - int(self.recorded()))
        return left * self.slice_bytes + REPORT_RESERVE

    def _png_bytes(self, rgb: bool = False) -> int:
        h, w = self.image_shape[:2]
        return h * w * (3 if rgb or len(self.image_shape) == 3 else 1) + 65536

    def room(self, output: str, nbytes: int) -> bool:
        """Whether ``output`` may write ``nbytes`` now (see the module docstring): false
        once it gave way; the raw frames keep a margin for the PNGs' rest as well."""
        if output in self.disabled:
            return False
        try:
            free = shutil.disk_usage(self.out).free
        except OSError:
            return True
        need = self._reserve() + nbytes
        if output == "raw":
            left = max(0, self.slices - int(self.recorded()))
            need += 2 * left * self._png_bytes()
        if free < need:
            self._give_up(output, f"the disk is nearly full ({free} bytes free; the rest of the "
                                  f"recording and the report need {self._reserve()})")
            return False
        return True

    def _give_up(self, output: str, why: str, detail: str | None = None) -> None:
        if output not in self.disabled:
            self.disabled[output] = why
            self.lost.append({"output": output, "reason": why, **({"at": detail} if detail else {})})

    def _write(self, output: str, path: Path, nbytes: int, write) -> bool:
        """Write one optional file (atomically), giving way on a full disk."""
        if not self.room(output, nbytes):
            return False
        try:
            write(path)
        except OSError as e:
            why = "the disk is full" if e.errno == errno.ENOSPC else f"{e.strerror or e}"
            self._give_up(output, f"{why} (writing {path.name})", str(path))
            return False
        return True

    # ------------------------------------------------------------------ outputs
    def picture(self, image: np.ndarray) -> np.ndarray:
        return display_u8(image, self.window)

    def coded_picture(self, image: np.ndarray, depth: np.ndarray | None, geometry
                      ) -> np.ndarray | None:
        """The depth-coded picture (with its colour bar) of a grey image whose depth map
        (µm along the rays of ``geometry``) is known; None otherwise."""
        if depth is None or geometry is None or self.window is None or image.ndim != 2:
            return None
        from .pictures import depth_coded, with_depth_legend

        z_um = geometry.sample_z(depth) * self.spacing[0]
        return with_depth_legend(depth_coded(image, z_um, self.window, self.z_range),
                                 self.z_range)

    def live(self, image: np.ndarray, nz: int, depth: np.ndarray | None = None) -> None:
        """The live image after ``nz`` slices: kept for the animation, written as PNG
        (and, with --raw, as float32 pages of live.tif); with its depth map also as the
        depth-coded PNG."""
        u8 = self.picture(image)
        self.frames[nz] = u8
        path = self.slices_dir / f"acc-{nz:04d}.png"
        self._write("live", path, self._png_bytes(),
                    lambda p: write_png_u8(p, u8, self._meta(nz)))
        coded = self.coded_picture(image, depth, self.geometry)
        if coded is not None:
            self.coded[nz] = coded
            dpath = self.slices_dir / f"depth-{nz:04d}.png"
            self._write("depth", dpath, self._png_bytes(rgb=True),
                        lambda p: write_png_u8(p, coded, {**self._meta(nz),
                                                          "depth_um_range": list(self.z_range)}))
        if self._raw_spec is not None:
            self._raw_pending[nz] = np.asarray(image, np.float32)
            self._raw_flush()

    def _planes(self, image: np.ndarray) -> list[np.ndarray]:
        """A live image as float32 pages: one (grey), R, G, B, A (alpha), or R, G, B (the
        blend of several channels)."""
        return [image] if image.ndim == 2 else [image[..., c] for c in range(image.shape[-1])]

    def _raw_flush(self) -> None:
        from .recording import Recording, RecordingError

        while self._raw_next in self._raw_pending and "raw" not in self.disabled:
            img = self._raw_pending.pop(self._raw_next)
            planes = self._planes(img)
            if not self.room("raw", sum(p.nbytes for p in planes) + 4096):
                break
            try:
                if self._raw is None:
                    spacing, step_um, overwrite = self._raw_spec
                    self._raw = Recording(
                        self.out / "live.tif", shape_yx=img.shape[:2], dtype=np.float32,
                        spacing=(float(spacing[0]) / len(planes), spacing[1], spacing[2]),
                        overwrite=overwrite,
                        metadata={"lscem_live": 1, "mode": self.mode,
                                  "planes_per_image": len(planes),
                                  "planes": ["value"] if len(planes) == 1 else ["R", "G", "B", "A"][:len(planes)],
                                  "page": "plane p of the live image after slice k is page "
                                          "(k - 1) * planes_per_image + p"})
                for p in planes:
                    self._raw.append(np.ascontiguousarray(p), depth_um=self._raw_next * 1.0,
                                     timestamp=0.0)
                self.written["raw"] = str(self.out / "live.tif")
                self._raw_next += 1
            except (RecordingError, OSError) as e:
                self._give_up("raw", f"{e}")
                break

    def close(self) -> None:
        if self._raw is not None:
            self._raw.close()
            self._raw = None
        # a second Ctrl-C that ended a picture's write mid-way leaves its temporary
        from .outputs import remove_temporaries

        for folder in (self.out, self.slices_dir):
            if folder.is_dir():
                remove_temporaries(folder)

    def overview(self, image: np.ndarray, nz: int, depth: np.ndarray | None = None,
                 geometry=None) -> None:
        """The oblique overview: depth-coded where its mode has a depth map, else grey."""
        path = self.out / "overview.png"
        pic = self.coded_picture(image, depth, geometry)
        if pic is None:
            pic = self.picture(image)
        self.last["overview"] = pic
        if self._write("overview", path, self._png_bytes(rgb=True),
                       lambda p: write_png_u8(p, pic, self._meta(nz))):
            self.written["overview"] = str(path)

    def newest(self, slice2d: np.ndarray, k: int) -> None:
        """Slice ``k`` (0-based) as acquired, through the display window."""
        from .outputs import default_window, display_u8

        win = self.grey or default_window(np.asarray(slice2d))

        pic = display_u8(slice2d, win)
        self.last["newest"] = pic
        path = self.out / "newest.png"
        if self._write("newest", path, pic.size + 65536,
                       lambda p: write_png_u8(p, pic, {"slice": int(k) + 1, "window": list(win),
                                                       "depth_um": float(k) * self.step_um})):
            self.written["newest"] = str(path)

    def side(self, data: np.ndarray, nz: int) -> None:
        """The x-z section of the ``nz`` slices so far (lscem.pictures.side_view)."""
        from .outputs import default_window
        from .pictures import side_view, with_depth_axis

        win = self.grey or default_window(np.asarray(data[:nz]))
        sec = side_view(data, nz, self.spacing, win, total=self.slices, half_um=SIDE_HALF_UM)
        pic = with_depth_axis(sec, self.spacing[0], sec.shape[0] // self.slices, nz)
        self.last["side"] = pic
        path = self.out / "side.png"
        if self._write("side", path, pic.size + 65536,
                       lambda p: write_png_u8(p, pic, {"slices": int(nz), "window": list(win),
                                                       "half_um": SIDE_HALF_UM})):
            self.written["side"] = str(path)

    def montage(self) -> None:
        """montage.png: the last live image (depth-coded where it is), the overview, the
        newest slice and the side view, captioned."""
        from .pictures import montage

        if not self.frames:
            return
        nz = max(self.frames)
        top = [(self.coded.get(nz, self.frames[nz]), f"live {self.mode}, {nz} slices")]
        for key, cap in (("overview", "overview"), ("newest", f"slice {nz} as acquired")):
            if key in self.last:
                top.append((self.last[key], cap))
        rows = [top]
        if "side" in self.last:
            rows.append([(self.last["side"], "side view (x-z section, middle rows)")])
        pic = montage(rows)
        path = self.out / "montage.png"
        if self._write("montage", path, pic.size + 65536,
                       lambda p: write_png_u8(p, pic, {"slices": int(nz)})):
            self.written["montage"] = str(path)

    def animation(self) -> None:
        if not self.frames:
            return
        from PIL import Image

        counts = sorted(self.frames)
        frames = [self.coded.get(c, self.frames[c]) for c in counts]
        path = self.out / "accumulation.gif"

        def gif(p):
            ims = [Image.fromarray(f) for f in frames]
            if ims[0].mode != "L":
                ims = [im.convert("P", palette=Image.Palette.ADAPTIVE) for im in ims]
            durations = [max(20, self.frame_ms)] * len(ims)
            durations[-1] = max(durations[-1], 1500)          # hold the final image
            atomic_write(p, lambda tmp: ims[0].save(tmp, format="GIF", save_all=True,
                                                    append_images=ims[1:], duration=durations,
                                                    loop=0))
        if self._write("animation", path, len(frames) * self._png_bytes() // 2, gif):
            self.written["animation"] = str(path)

    def _meta(self, nz: int) -> dict:
        m = {"mode": self.mode, "slices": int(nz)}
        if self.window is not None:
            m["window"] = list(self.window)
        return m

    # ------------------------------------------------------------------ report
    def slice_pngs(self, prefix: str = "acc") -> list[str]:
        return [str(self.slices_dir / f"{prefix}-{c:04d}.png") for c in sorted(self.frames)
                if (self.slices_dir / f"{prefix}-{c:04d}.png").is_file()]

    def report_fields(self) -> dict:
        """``display`` (the window) and ``lost`` (what gave way and why) for the report."""
        return {"display": {"window": list(self.window) if self.window else None,
                            "rule": "lscem.outputs.default_window unless --window"},
                "lost": list(self.lost)}

    def outputs(self, recording) -> dict:
        out = {"recording": str(recording), "report": str(self.out / "session.json"),
               "slices": self.slice_pngs()}
        coded = self.slice_pngs("depth")
        if coded:
            out["depth_slices"] = coded
        out.update(self.written)
        return out

    def write_report(self, session, *, recording, extra: dict) -> str | None:
        """Write session.json; returns an error text if even that failed."""
        try:
            session.write_report(self.out / "session.json", outputs=self.outputs(recording),
                                 extra={**extra, **self.report_fields()})
        except OSError as e:
            tmp = self.out / "session.json.tmp"
            if tmp.exists():
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
            return f"cannot write {self.out / 'session.json'}: {e.strerror or e}"
        return None
