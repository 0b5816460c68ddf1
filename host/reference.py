"""Independent float64 NumPy/SciPy reference of the ray caster.

Written from the conventions in :mod:`lscem.view` without using its code: the rotation
comes from ``scipy.spatial.transform.Rotation``, samples are interpolated by
``scipy.ndimage.map_coordinates(order=1)`` in float64, and compositing is a plain
front-to-back loop.  Tests and benchmarks validate the kernels against it.

Which samples a ray takes is decided the way the kernels specify it, in float32: the
ray's sample-0 position ``p00 + px*du + py*dv`` and the bounds ``(lo - p) / d`` are
evaluated in float32 arithmetic (NumPy float32, no fused multiply-add), so that a sample
lying within rounding of the volume's faces is in or out for both alike.  The values are
then taken at the float64 positions ``P + n * D`` (``march="float"``: the kernel adds D
in float32, so the two differ in the last bits), or, for the fixed-point march
(``march="fixed"``, build parameter ``MARCH``), at exactly the positions the kernel
takes: ``(P0 + n * D0) / 2**fix_bits`` with ``P0 = rint(P * 2**fix_bits)`` and
``D0 = rint(D * 2**fix_bits)`` from the float32 values, in int64.
:func:`reference_render` also returns how many rays decide differently in float64
(``ambiguous``), a sanity figure.
"""

from __future__ import annotations


import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

__all__ = ["reference_geometry", "reference_render", "reference_finish"]


def reference_geometry(view, shape_zyx, spacing_zyx):
    """(p00, du, dv, dstep, dt) in index space (x, y, z order), float64; for a
    perspective view (eye, ddu, ddv, dir00, dt, n_eye): pixel (px, py) looks along
    dir00 + px*ddu + py*ddv from the eye, its sample 0 n_eye steps of dt µm out."""
    nz, ny, nx = shape_zyx
    sp = np.array(spacing_zyx[::-1], dtype=np.float64)
    n = np.array([nx, ny, nz], dtype=np.float64)
    rot = Rotation.from_euler("xyz", view.rotate, degrees=True).as_matrix()  # Rz Ry Rx
    ex, ey, ez = rot.T[:, 0], rot.T[:, 1], rot.T[:, 2]
    w, h = view.size
    if getattr(view, "perspective", None) is not None:
        fov = np.radians(view.perspective)
        pitch = 2 * np.tan(fov / 2) / view.zoom / max(h - 1, 1)   # per unit distance
        half_diag = np.linalg.norm((n - 1) * sp) / 2
        dist = view.distance if view.distance is not None else half_diag / np.sin(fov / 2)
        eye = (n - 1) / 2 * sp + view.pan[0] * ex + view.pan[1] * ey - dist * ez
        dt = view.step / np.max(np.abs(ez / sp))
        dir00 = (ez - (w - 1) / 2 * pitch * ex - (h - 1) / 2 * pitch * ey) / sp
        out = [eye / sp, pitch * ex / sp, pitch * ey / sp, dir00]
        for v in out[1:]:
            v[np.abs(v) < 1e-12] = 0.0
        return (*out, float(dt), float(max(0, np.floor((dist - half_diag) / dt) - 1)))
    pitch = max((nx - 1) * sp[0] / max(w - 1, 1), (ny - 1) * sp[1] / max(h - 1, 1)) / view.zoom
    centre = (n - 1) / 2 * sp                      # µm, origin at voxel (0,0,0)
    # plane through voxel (0,0,0) perpendicular to ez: points x with x . ez = 0
    dir_idx = ez / sp
    dt = view.step / np.max(np.abs(dir_idx))
    s0 = np.array([-(w - 1) / 2 * pitch + view.pan[0], -(h - 1) / 2 * pitch + view.pan[1]])
    q = centre + s0[0] * ex + s0[1] * ey           # on the plane through the centre
    q = q - (q @ ez) * ez                          # moved along ez onto the plane x.ez = 0
    p00 = q / sp
    du, dv = ex * pitch / sp, ey * pitch / sp
    dstep = dir_idx * dt
    for v in (du, dv, dstep):
        v[np.abs(v) < 1e-12] = 0.0
    return p00, du, dv, dstep, float(dt)


def _clip_constraints(view, spacing_zyx):
    """The view's clip box and planes as (a, e, lo, hi) constraints lo <= a.p + e <= hi on
    index-space positions p (x, y, z): written from the View's definition (µm from voxel
    (0, 0, 0); planes keep n.p >= d)."""
    sp = np.array(spacing_zyx[::-1], dtype=np.float64)
    out = []
    box = getattr(view, "clip_box", None)
    if box is not None:
        z0, z1, y0, y1, x0, x1 = box
        for axis, (lo, hi) in enumerate(((x0, x1), (y0, y1), (z0, z1))):
            a = np.zeros(3)
            a[axis] = 1.0
            out.append((a, lo / sp[axis], hi / sp[axis]))
    for nx_, ny_, nz_, d in getattr(view, "clip_planes", ()):
        n = np.array([nx_, ny_, nz_], dtype=np.float64)
        norm = np.sqrt(n @ n)
        out.append((n / norm * sp, d / norm, np.inf))
    return out


def _ranges(p, d, bounds, dtype, clip=()):
    """Sample index range per ray, arithmetic in ``dtype``: the bounds per axis (lo, hi,
    lower bound open), then the clip constraints along their projections."""
    nmin, nmax = _interval(p, d, bounds, dtype, clip)
    cnt = nmax - nmin + 1
    ok = np.isfinite(cnt) & (cnt > 0)
    return np.where(ok, nmin, 0).astype(np.int64), np.where(ok, cnt, 0).astype(np.int64)


def _interval(p, d, bounds, dtype, clip=()):
    """(nmin, nmax) per ray, arithmetic in ``dtype`` (+-inf where unbounded); ``d`` one
    step (3,) for all rays or one per ray (H, W, 3)."""
    p = p.astype(dtype)
    d = np.broadcast_to(np.asarray(d).astype(dtype), p.shape)
    nmin = np.full(p.shape[:-1], -np.inf, dtype)
    nmax = np.full(p.shape[:-1], np.inf, dtype)
    cons = [(p[..., a], d[..., a], lo, hi, lopen) for a, (lo, hi, lopen) in enumerate(bounds)]
    for a, lo, hi in clip:
        a = a.astype(dtype)
        s = (a[0] * p[..., 0] + a[1] * p[..., 1]) + a[2] * p[..., 2]
        ds = (a[0] * d[..., 0] + a[1] * d[..., 1]) + a[2] * d[..., 2]
        cons.append((s, ds, lo, hi, 0))
    for pa, da, lo, hi, lopen in cons:
        lo, hi = dtype(lo), dtype(hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = (lo - pa) / da
            y = (hi - pa) / da
        inside = ((pa > lo) if lopen else (pa >= lo)) & (pa <= hi)
        mn = np.where(da > 0, np.floor(x) + 1 if lopen else np.ceil(x),
                      np.where(da < 0, np.ceil(y), np.where(inside, -np.inf, np.inf)))
        mx = np.where(da > 0, np.floor(y),
                      np.where(da < 0, np.ceil(x) - 1 if lopen else np.floor(x),
                               np.where(inside, np.inf, -np.inf)))
        nmin = np.maximum(nmin, mn)
        nmax = np.minimum(nmax, mx)
    return nmin, nmax


def _ranges_exact(p, d, bounds):
    """Sample index range per ray for integer positions p + n*d (the fixed-point march):
    lo (<) <= p + n*d <= hi exactly, by Python's floor division; ``d`` (3,) or per ray."""
    d = np.broadcast_to(d, p.shape)
    nmin = np.full(p.shape[:-1], -(10 ** 9), np.int64)
    nmax = np.full(p.shape[:-1], 10 ** 9, np.int64)
    for a, (lo, hi, lopen) in enumerate(bounds):
        da, pa = d[..., a], p[..., a]
        dd = np.where(da == 0, 1, da)
        inside = ((pa > lo) if lopen else (pa >= lo)) & (pa <= hi)
        up_mn = (lo - pa) // dd + 1 if lopen else -((pa - lo) // dd)
        dn_mx = -((pa - lo) // dd) - 1 if lopen else (lo - pa) // dd
        nmin = np.maximum(nmin, np.where(da > 0, up_mn, np.where(
            da < 0, -((pa - hi) // dd), np.where(inside, -(10 ** 9), 10 ** 9))))
        nmax = np.minimum(nmax, np.where(da > 0, (hi - pa) // dd, np.where(
            da < 0, dn_mx, np.where(inside, 10 ** 9, -(10 ** 9)))))
    ok = nmax >= nmin
    return np.where(ok, nmin, 0), np.where(ok, nmax - nmin + 1, 0)


def reference_render(stack, spacing, view, mode, *, threshold=None, tf=None, ert=None,
                     tf_size=256, z_offset=0, global_nz=None, geometry=None, march="float",
                     fix_bits=16, shading=None):
    """Render ``stack`` (z, y, x) in float64; returns (partial (H, W, 4), info dict).

    ``stack`` may be one part of a larger volume: its first slice has global index
    ``z_offset`` and the whole volume has ``global_nz`` slices (the geometry is that of
    the whole).  The partial form is that of kernels/include/composite.h.

    ``geometry`` = (p00, du, dv, dstep, dt) overrides :func:`reference_geometry`, so that
    a test can hand both sides bit-identical float32 ray parameters (after checking
    separately that the two geometries agree).  ``march``/``fix_bits``: the kernel's
    MARCH and FIX_BITS (see the module docstring).

    ``shading`` (an object with ambient, diffuse, specular, shininess, gradient_opacity:
    lscem.Shading) shades alpha and nearest: the gradient by central differences of the
    trilinear field one voxel either side along each axis (neighbour positions clamped
    to the stack's box, as the kernels clamp every position), in value units per µm;
    Blinn-Phong with the light at the eye, two-sided; gradient-modulated opacity
    ``min(1, |g| / gradient_opacity)``; nearest keeps the hit's shade factor in w.
    """
    if march not in ("float", "fixed"):
        raise ValueError(f"march must be 'float' or 'fixed', got {march!r}")
    vol = np.asarray(stack, dtype=np.float64)
    nzl, ny, nx = vol.shape
    gnz = global_nz if global_nz is not None else z_offset + nzl
    if geometry is None:
        geometry = reference_geometry(view, (gnz, ny, nx), spacing)
    persp = getattr(view, "perspective", None) is not None
    p00, du, dv, dstep, dt = (np.asarray(g, np.float64) if i < 4 else float(g)
                              for i, g in enumerate(geometry[:5]))
    w, h = view.size
    f32 = np.float32
    px = np.arange(w, dtype=f32)[None, :, None]
    py = np.arange(h, dtype=f32)[:, None, None]
    if persp:
        # kernel order (ray.h): dir = (dir00 + px*ddu) + py*ddv, scaled to dt µm, sample 0
        # at eye + n_eye * D, all in float32; values at the float64 step of the same ray
        n_eye = float(geometry[5])
        sp32 = np.array(spacing[::-1], dtype=f32)
        d = (dstep.astype(f32) + px * du.astype(f32)) + py * dv.astype(f32)
        m = d * sp32
        d32 = d * (f32(dt) / np.sqrt((m[..., 0] * m[..., 0] + m[..., 1] * m[..., 1])
                                     + m[..., 2] * m[..., 2]))[..., None]
        p32 = p00.astype(f32) + f32(n_eye) * d32
        d64 = (dstep + px.astype(np.float64) * du) + py.astype(np.float64) * dv
        d64 = d64 * (dt / np.linalg.norm(d64 * np.array(spacing[::-1]), axis=-1))[..., None]
        dstep = d64
    else:
        p32 = (p00.astype(f32) + px * du.astype(f32)) + py * dv.astype(f32)   # kernel order
        d32 = dstep.astype(f32)
    bounds = [(0.0, nx - 1.0, 0), (0.0, ny - 1.0, 0),
              (float(z_offset), float(z_offset + nzl - 1), 1 if z_offset > 0 else 0)]
    clip = _clip_constraints(view, spacing)
    n0, cnt = _ranges(p32, d32, bounds, f32, clip)
    n0_64, cnt_64 = _ranges(p32.astype(np.float64), dstep, bounds, np.float64, clip)
    ambiguous = int(np.count_nonzero((n0 != n0_64) | (cnt != cnt_64)))
    p = p32.astype(np.float64)
    if march == "fixed":
        # the kernel's integers: P0 and D rounded once, the samples inside decided on them
        one = 2.0 ** int(fix_bits)
        p_fix = np.clip(np.rint(p * one), -2.0 ** 30, 2.0 ** 30).astype(np.int64)
        d_fix = np.rint(np.asarray(d32, np.float64) * one).astype(np.int64)
        fbounds = [(int(round(lo * one)), int(round(hi * one)), lopen)
                   for lo, hi, lopen in bounds]
        n0, cnt = _ranges_exact(p_fix, d_fix, fbounds)
        if clip:   # the clip is decided on the float32 positions, as for the float march
            cmin, cmax = _interval(p32, d32, [], f32, clip)
            lo = np.maximum(n0, np.clip(cmin, -1e9, 1e9).astype(np.int64))
            hi = np.minimum(n0 + cnt - 1, np.clip(cmax, -1e9, 1e9).astype(np.int64))
            ok = (cnt > 0) & (hi >= lo)
            n0, cnt = np.where(ok, lo, 0), np.where(ok, hi - lo + 1, 0)
    out = np.zeros((h, w, 4))
    if mode == "mip":
        out[..., 0] = -np.inf
        out[..., 2] = np.inf
    elif mode == "minip":
        out[..., 0] = np.inf
        out[..., 2] = np.inf
    elif mode == "nearest":
        out[..., 1] = np.inf
    if mode == "alpha":
        size = tf_size
        u_rows = np.linspace(0, 1, size)
        src = np.linspace(0, 1, tf.table.shape[0])
        table = np.stack([np.interp(u_rows, src, tf.table[:, c]) for c in range(4)], axis=1)
        table[:, 3] = 1 - (1 - table[:, 3]) ** (dt / tf.unit)
    sp64 = np.array(spacing[::-1], dtype=np.float64)
    if shading is not None:
        if persp:      # towards the eye along each ray
            light = -(np.broadcast_to(dstep, (h, w, 3)) * sp64)
        else:
            rot = Rotation.from_euler("xyz", view.rotate, degrees=True).as_matrix()
            light = np.broadcast_to(-rot.T[:, 2], (h, w, 3))
        light = light / np.linalg.norm(light, axis=-1, keepdims=True)

    def fetch(pos):
        coords = np.stack([pos[:, 2] - z_offset, pos[:, 1], pos[:, 0]])
        coords[0] = np.clip(coords[0], 0, nzl - 1)
        coords[1] = np.clip(coords[1], 0, ny - 1)
        coords[2] = np.clip(coords[2], 0, nx - 1)
        return ndimage.map_coordinates(vol, coords, order=1, mode="nearest")

    def shade_terms(pos, lt):
        g = np.empty_like(pos)
        for a in range(3):
            e = np.zeros(3)
            e[a] = 1.0
            g[:, a] = (fetch(pos + e) - fetch(pos - e)) / (2 * sp64[a])
        gm = np.linalg.norm(g, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            ndl = np.where(gm > 0, np.abs(np.sum(g * lt, axis=1)) / gm, 0.0)
        return np.minimum(ndl, 1.0), gm

    done = np.zeros((h, w), bool)
    for i in range(int(cnt.max(initial=0))):
        act = (cnt > i) & ~done
        if not act.any():
            break
        n = (n0 + i)[act]
        if march == "fixed":
            df = np.broadcast_to(d_fix, p_fix.shape)[act]
            pos = (p_fix[act] + n[:, None] * df) / one
        else:
            pos = p[act] + n[:, None] * np.broadcast_to(dstep, p.shape)[act]
        v = fetch(pos)
        if shading is not None:
            ndl, gm = shade_terms(pos, light[act])
            lit = shading.ambient + shading.diffuse * ndl
            spec = shading.specular * ndl ** shading.shininess
        o = out[act]
        if mode in ("mip", "minip"):
            win = v > o[:, 0] if mode == "mip" else v < o[:, 0]   # the first extremum
            o[win, 0] = v[win]
            o[win, 2] = n[win] * dt
            o[:, 1] += 1
        elif mode == "average":
            o[:, 0] += v
            o[:, 1] += 1
        elif mode == "nearest":
            hit = v >= threshold
            o[hit, 0] = v[hit]
            o[hit, 1] = n[hit] * dt
            o[hit, 2] = 1
            if shading is not None:
                o[hit, 3] = (lit + spec)[hit]
            d = done[act]
            d[hit] = True
            done[act] = d
        elif mode == "alpha":
            u = np.clip((v - tf.lo) / (tf.hi - tf.lo), 0, 1) * (size - 1)
            k = np.minimum(u.astype(np.int64), size - 2)
            f = (u - k)[:, None]
            c = table[k] + f * (table[k + 1] - table[k])
            if shading is not None:
                if shading.gradient_opacity is not None:
                    c[:, 3] *= np.minimum(gm / shading.gradient_opacity, 1.0)
                c[:, :3] = c[:, :3] * lit[:, None] + spec[:, None]
            wgt = (1 - o[:, 3]) * c[:, 3]
            o[:, :3] += wgt[:, None] * c[:, :3]
            o[:, 3] += wgt
            if ert is not None:
                d = done[act]
                d |= o[:, 3] >= ert
                done[act] = d
        out[act] = o
    return out, {"ambiguous": ambiguous, "samples": int(cnt.sum()), "dt": dt,
                 "n0": n0, "count": cnt}


def reference_finish(mode, partial, shaded=False):
    """Display image from a reference partial image (as :func:`lscem.render.finish`;
    shaded nearest: value times shade)."""
    p = partial
    if mode in ("mip", "minip"):
        return np.where(p[..., 1] > 0, p[..., 0], 0.0)
    if mode == "average":
        return np.where(p[..., 1] > 0, p[..., 0] / np.maximum(p[..., 1], 1), 0.0)
    if mode == "nearest":
        return np.where(p[..., 2] > 0, p[..., 0] * (p[..., 3] if shaded else 1.0), 0.0)
    return p
