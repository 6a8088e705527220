"""A vectorised NumPy ray caster of analytic shapes: colour and object-id images of a stereo rig.

Frames: the scene is built in a **world** frame (metres, z up, ground plane z = 0). Each camera's
pixels are undistorted with its ``K`` and ``D`` (``cv2.undistortPoints`` iterated to convergence), so
the rendered images match the rig exactly, lens distortion included: a world point seen at pixel
``(u, v)`` is where ``cv2.projectPoints`` puts it. Pixel centres are at integer ``(u, v)`` (OpenCV).

Shading model (linear RGB, albedo in [0, 1]): ``albedo * (ambient * sky_tint + sun * max(0, n.s) *
visible_to_sun)`` with shadow rays cast against every shape, then exposure, a display gamma of 1/2.2,
optical blur, sensor noise and optional JPEG compression. Pixels on an object-id edge are supersampled
2x2; the id image holds the object of the ray through the pixel centre.

Shapes: :class:`Frustum` (tapered cylinder with a top cap: poles, trunks, cables), :class:`Slabs`
(convex polyhedron as an intersection of slabs: boxes, hexagonal nuts), :class:`CrossarmBox` (a box
whose front face has through-holes), :class:`Ellipsoid` (tree crowns) and :class:`Ground`.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

log = logging.getLogger(__name__)

_EPS = 1e-6
_INF = np.inf


# ------------------------------------------------------------------------------------------- texture
class Texture:
    """A tileable fractal-noise texture (zero mean, unit std), sampled bilinearly with wrap-around.

    Args:
        rng: the scene's random generator.
        size: texture side in texels (power of two).
        beta: spectral slope; amplitude falls as ``1 / f**beta``.
    """

    def __init__(self, rng: np.random.Generator, size: int = 256, beta: float = 1.1):
        white = rng.standard_normal((size, size))
        fy = np.fft.fftfreq(size)[:, None]
        fx = np.fft.fftfreq(size)[None, :]
        f = np.sqrt(fx * fx + fy * fy)
        f[0, 0] = 1.0
        spec = np.fft.fft2(white) / f**beta
        spec[0, 0] = 0.0
        tex = np.real(np.fft.ifft2(spec))
        tex = (tex - tex.mean()) / (tex.std() + 1e-12)
        self.size = size
        self.data = tex.astype(np.float32)

    def sample(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Texture values at texel coordinates ``u`` (column) and ``v`` (row): ``(N,)`` float32."""
        n = self.size
        u0f = np.floor(u)
        v0f = np.floor(v)
        fu = (u - u0f).astype(np.float32)
        fv = (v - v0f).astype(np.float32)
        u0 = u0f.astype(np.int64) & (n - 1)
        v0 = v0f.astype(np.int64) & (n - 1)
        u1 = (u0 + 1) & (n - 1)
        v1 = (v0 + 1) & (n - 1)
        t = self.data
        top = t[v0, u0] * (1 - fu) + t[v0, u1] * fu
        bot = t[v1, u0] * (1 - fu) + t[v1, u1] * fu
        return top * (1 - fv) + bot * fv


@dataclass
class Material:
    """Surface appearance.

    Attributes:
        color: ``(3,)`` linear RGB albedo in [0, 1].
        fine: relative amplitude of the fine texture (per-pixel texture for stereo matching).
        coarse: relative amplitude of the coarse texture (stains, shading variation).
        scale: texels per metre of the fine texture.
        offset: texture offset in texels (decorrelates shapes).
        pattern: ``""``, ``"sidewalk"`` (tile joints), ``"windows"`` (dark window grid), ``"bark"``
            (vertical streaks), ``"leaves"`` (strong green clumps).
        tint_noise: per-channel noise amplitude (colour variation, e.g. foliage).
    """

    color: np.ndarray
    fine: float = 0.06
    coarse: float = 0.08
    scale: float = 180.0
    offset: tuple[float, float] = (0.0, 0.0)
    pattern: str = ""
    tint_noise: float = 0.0
    params: dict = field(default_factory=dict)

    def albedo(self, tex: Texture, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Albedo at surface coordinates ``s``, ``t`` (metres): ``(N, 3)`` float32."""
        ou, ov = self.offset
        sc = self.scale
        fine = tex.sample(s * sc + ou, t * sc + ov)
        coarse = tex.sample(s * (sc * 0.06) + ov, t * (sc * 0.06) + ou)
        k = 1.0 + self.fine * fine + self.coarse * coarse
        if self.pattern == "bark":
            k = k + 0.12 * tex.sample(s * sc * 2.0 + ou, t * sc * 0.1 + ov)
        elif self.pattern == "sidewalk":
            step = self.params.get("tile", 1.0)
            ds = np.abs(((s / step) + 0.5) % 1.0 - 0.5) * step
            dt = np.abs(((t / step) + 0.5) % 1.0 - 0.5) * step
            k = k * np.where(np.minimum(ds, dt) < 0.008, 0.55, 1.0)
        k = np.clip(k, 0.2, 2.0).astype(np.float32)
        out = self.color[None, :].astype(np.float32) * k[:, None]
        if self.pattern == "windows":
            p = self.params
            ws, wt = p.get("pitch", (3.0, 3.2))
            fs = ((s - p.get("s0", 0.0)) / ws) % 1.0
            ft = ((t - p.get("t0", 0.0)) / wt) % 1.0
            s_lo, s_hi = p.get("win_s", (0.25, 0.75))
            t_lo, t_hi = p.get("win_t", (0.3, 0.8))
            win = (fs > s_lo) & (fs < s_hi) & (ft > t_lo) & (ft < t_hi) & (t > p.get("t_min", 1.0))
            glass = np.array(p.get("glass", (0.05, 0.07, 0.09)), dtype=np.float32)
            out[win] = glass[None, :] * (1.0 + 0.3 * fine[win, None])
        if self.pattern == "leaves" or self.tint_noise:
            amp = self.tint_noise or 0.4
            g = tex.sample(s * sc * 0.5 + 17.0 + ou, t * sc * 0.5 + 31.0 + ov)
            out = out * np.clip(1.0 + amp * g, 0.15, 2.5)[:, None]
        return np.clip(out, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------- shapes
class Shape:
    """Base class. ``obj`` is the id written to the object-id image (0 = unlabelled background)."""

    obj: int = 0
    casts_shadow: bool = True
    aabb: tuple[np.ndarray, np.ndarray] | None = None

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Ray parameter of the first hit, ``(N,)`` float64, ``inf`` where missed.

        Args:
            o: ``(N, 3)`` ray origins, or ``(3,)`` one origin for all rays, world frame, metres.
            d: ``(N, 3)`` unit ray directions, world frame.
        """
        raise NotImplementedError

    def surface(self, p: np.ndarray, d: np.ndarray, tex: Texture) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At hit points ``p`` ``(N, 3)`` seen along ``d``: unit normals ``(N, 3)``, albedo ``(N, 3)``, ids ``(N,)``."""
        raise NotImplementedError


class Ground(Shape):
    """The plane z = 0: road where ``y < y_curb`` or ``y > y_far``, sidewalk between them."""

    casts_shadow = False

    def __init__(self, road: Material, sidewalk: Material, y_curb: float, y_far: float,
                 lane_y: float | None = None, lane_color=(0.55, 0.55, 0.5)):
        self.road, self.sidewalk = road, sidewalk
        self.y_curb, self.y_far = y_curb, y_far
        self.lane_y = lane_y
        self.lane_color = np.array(lane_color, dtype=np.float32)

    def intersect(self, o, d):
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[..., 2] / dz
        return np.where((dz < -1e-9) & (t > _EPS), t, _INF)

    def surface(self, p, d, tex):
        n = np.zeros_like(p)
        n[:, 2] = 1.0
        x, y = p[:, 0], p[:, 1]
        side = (y >= self.y_curb) & (y <= self.y_far)
        alb = np.empty((len(p), 3), dtype=np.float32)
        if side.any():
            alb[side] = self.sidewalk.albedo(tex, x[side], y[side])
        if (~side).any():
            alb[~side] = self.road.albedo(tex, x[~side], y[~side])
            if self.lane_y is not None:
                lane = (~side) & (np.abs(y - self.lane_y) < 0.06) & ((x % 6.0) < 3.0)
                alb[lane] = self.lane_color
        curb = np.abs(y - self.y_curb) < 0.12
        alb[curb] *= 0.8
        return n, alb, np.zeros(len(p), dtype=np.int32)


class Frustum(Shape):
    """A tapered cylinder (cone frustum) from ``base`` along unit ``axis`` for ``length`` metres.

    Radius ``r0`` at the base, ``r1`` at the top; closed by a flat cap at the top (the base sits on the
    ground or inside another shape). Surface coordinates: arc length around the axis and height.
    """

    def __init__(self, base, axis, length: float, r0: float, r1: float, material: Material, obj: int = 0,
                 casts_shadow: bool = True):
        self.base = np.asarray(base, dtype=np.float64)
        a = np.asarray(axis, dtype=np.float64)
        self.axis = a / np.linalg.norm(a)
        self.length, self.r0, self.r1 = float(length), float(r0), float(r1)
        self.k = (self.r1 - self.r0) / self.length
        self.material, self.obj, self.casts_shadow = material, obj, casts_shadow
        ref = np.array([1.0, 0.0, 0.0]) if abs(self.axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        self.e1 = np.cross(self.axis, ref)
        self.e1 /= np.linalg.norm(self.e1)
        self.e2 = np.cross(self.axis, self.e1)
        top = self.base + self.length * self.axis
        ext = np.sqrt(np.clip(1.0 - self.axis**2, 0.0, 1.0))
        lo = np.minimum(self.base - self.r0 * ext, top - self.r1 * ext)
        hi = np.maximum(self.base + self.r0 * ext, top + self.r1 * ext)
        self.aabb = (lo - 1e-6, hi + 1e-6)

    def boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Axis-aligned boxes of pieces of the frustum (tighter culling of long, thin, slanted shapes)."""
        # pieces that double in length away from both ends (0.5, 1, 2, 4 ... m): short where a long
        # cable starts near the camera, few where it runs far away
        L = self.length
        cuts = [0.0]
        step = 0.5
        while cuts[-1] + step < L / 2:
            cuts.append(cuts[-1] + step)
            step *= 2
        half = [c for c in cuts if c < L / 2]
        marks = sorted(set(half + [L - c for c in half] + [L / 2, L]))
        ext = np.sqrt(np.clip(1.0 - self.axis**2, 0.0, 1.0))
        out = []
        for h0, h1 in zip(marks[:-1], marks[1:]):
            p0, p1 = self.base + h0 * self.axis, self.base + h1 * self.axis
            r = max(self.radius_at(h0), self.radius_at(h1))
            out.append((np.minimum(p0, p1) - r * ext - 1e-6, np.maximum(p0, p1) + r * ext + 1e-6))
        return out

    def radius_at(self, h: np.ndarray | float) -> np.ndarray | float:
        return self.r0 + self.k * h

    def intersect(self, o, d):
        a, k, r0, L = self.axis, self.k, self.r0, self.length
        w = o - self.base
        wa = w @ a
        da = d @ a
        wp = w - wa[..., None] * a
        dp = d - da[:, None] * a
        rw = r0 + k * wa
        A = np.einsum("ij,ij->i", dp, dp) - k * k * da * da
        B = 2.0 * ((wp * dp).sum(-1) - k * rw * da)
        C = (wp * wp).sum(-1) - rw * rw
        disc = B * B - 4.0 * A * C
        ok = (disc >= 0) & (np.abs(A) > 1e-15)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = np.where(ok, (-B - sq) / (2.0 * A), _INF)
            t2 = np.where(ok, (-B + sq) / (2.0 * A), _INF)
        best = np.full(len(d), _INF)
        with np.errstate(invalid="ignore"):
            for t in (t1, t2):
                h = wa + t * da
                valid = (t > _EPS) & (h >= 0.0) & (h <= L) & (r0 + k * h > 0)
                best = np.where(valid & (t < best), t, best)
        # top cap
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (L - wa) / da
        q = wp + tc[:, None] * dp
        cap = (np.abs(da) > 1e-12) & (tc > _EPS) & (np.einsum("ij,ij->i", q, q) <= self.r1**2)
        best = np.where(cap & (tc < best), tc, best)
        return best

    def surface(self, p, d, tex):
        q = p - self.base
        h = q @ self.axis
        radial = q - h[:, None] * self.axis
        rn = np.linalg.norm(radial, axis=1)
        on_cap = (h > self.length - 1e-7) & (rn < self.r1 - 1e-6)
        ru = radial / np.maximum(rn, 1e-12)[:, None]
        n = ru - self.k * self.axis
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        n[on_cap] = self.axis
        ang = np.arctan2(radial @ self.e2, radial @ self.e1)
        s = ang * (0.5 * (self.r0 + self.r1))
        alb = self.material.albedo(tex, s, h)
        return n, alb, np.full(len(p), self.obj, dtype=np.int32)


class Slabs(Shape):
    """A convex polyhedron: the points with ``|n_i . (p - center)| <= half_i`` for every slab ``i``.

    Args:
        center: ``(3,)`` world point.
        normals: ``(S, 3)`` unit slab normals.
        halves: ``(S,)`` half-thicknesses, metres.
        bound: radius of a sphere about ``center`` that holds the shape (for culling).
        frame: ``(3, 3)`` rows = the directions used for the faces' texture coordinates.
    """

    def __init__(self, center, normals, halves, material: Material, obj: int = 0, bound: float | None = None,
                 casts_shadow: bool = True):
        self.center = np.asarray(center, dtype=np.float64)
        self.normals = np.asarray(normals, dtype=np.float64)
        self.halves = np.asarray(halves, dtype=np.float64)
        self.material, self.obj, self.casts_shadow = material, obj, casts_shadow
        if bound is None:
            bound = float(np.sqrt(np.sum(self.halves**2)))
        self.aabb = (self.center - bound, self.center + bound)

    def _slab_t(self, o, d):
        num = self.normals @ (self.center - o).T  # (S, N)
        den = self.normals @ d.T  # (S, N)
        den[np.abs(den) < 1e-15] = 1e-15  # parallel to a slab: +-huge t, right sign inside / outside
        inv = 1.0 / den
        tn = tf = None
        for i, half in enumerate(self.halves):
            ta = (num[i] - half) * inv[i]
            tb = (num[i] + half) * inv[i]
            lo = np.minimum(ta, tb)
            hi = np.maximum(ta, tb)
            tn = lo if tn is None else np.maximum(tn, lo)
            tf = hi if tf is None else np.minimum(tf, hi)
        return tn, tf

    def intersect(self, o, d):
        tn, tf = self._slab_t(o, d)
        hit = (tn <= tf) & (tf > _EPS)
        t = np.where(tn > _EPS, tn, tf)
        return np.where(hit, t, _INF)

    def _face(self, p):
        """Index of the slab and the sign of the face that ``p`` lies on."""
        rel = (p - self.center) @ self.normals.T  # (N, S)
        frac = np.abs(rel) / self.halves
        idx = np.argmax(frac, axis=1)
        sign = np.sign(rel[np.arange(len(p)), idx])
        return idx, sign, rel

    def surface(self, p, d, tex):
        idx, sign, rel = self._face(p)
        n = self.normals[idx] * sign[:, None]
        S = len(self.halves)
        a1 = rel[np.arange(len(p)), (idx + 1) % S]
        a2 = rel[np.arange(len(p)), (idx + 2) % S]
        if self.material.pattern == "windows":  # windows on the vertical faces only (slabs 0, 1 horizontal)
            alb = np.empty((len(p), 3), dtype=np.float32)
            top = idx == 2
            if (~top).any():
                # s along the face (horizontal), t = height
                s_face = np.where(idx == 0, rel[:, 1], rel[:, 0])
                alb[~top] = self.material.albedo(tex, s_face[~top], rel[~top, 2])
            if top.any():
                plain = Material(self.material.color * 0.8, fine=0.1, coarse=0.1, offset=self.material.offset)
                alb[top] = plain.albedo(tex, a1[top], a2[top])
        else:
            alb = self.material.albedo(tex, a1 + 3.0 * idx, a2)
        return n, alb, np.full(len(p), self.obj, dtype=np.int32)


def box(center, axes, halves, material: Material, obj: int = 0, casts_shadow: bool = True) -> Slabs:
    """An oriented box: ``axes`` ``(3, 3)`` rows are its unit edge directions, ``halves`` its half sizes."""
    return Slabs(center, axes, halves, material, obj, casts_shadow=casts_shadow)


def hex_prism(center, axis, up, across_flats: float, height: float, material: Material, obj: int = 0) -> Slabs:
    """A hexagonal prism (a nut): axis ``axis``, flats ``across_flats`` apart, ``height`` along the axis."""
    axis = np.asarray(axis, dtype=np.float64)
    axis /= np.linalg.norm(axis)
    u = np.asarray(up, dtype=np.float64)
    u = u - (u @ axis) * axis
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    normals = [axis] + [np.cos(a) * u + np.sin(a) * v for a in (0.0, np.pi / 3, 2 * np.pi / 3)]
    halves = [height / 2] + [across_flats / 2] * 3
    bound = float(np.hypot(across_flats / np.sqrt(3.0), height / 2))
    return Slabs(center, normals, halves, material, obj, bound=bound)


class CrossarmBox(Slabs):
    """A box with circular through-holes in its front face.

    The front face is the one whose outward normal is ``normal``. A ray that meets the front face inside
    a hole's disc is given that hole's id; :meth:`through_holes` follows it down the bore (to the bore's
    wall, or out of the back face).

    Args:
        center: centre of the box volume, world frame.
        axis, up, normal: unit directions along the arm, up, and out of the front face.
        length, height, depth: metres.
        hole_offsets: positions of the holes along ``axis`` from the front face's centre, metres.
        hole_radius: metres.
        hole_ids: object id per hole.
    """

    def __init__(self, center, axis, up, normal, length, height, depth, material: Material, obj: int,
                 hole_offsets, hole_radius: float, hole_ids, hole_color=(0.025, 0.025, 0.025)):
        super().__init__(center, [axis, up, normal], [length / 2, height / 2, depth / 2], material, obj)
        self.axis_dir = np.asarray(axis, dtype=np.float64)
        self.up = np.asarray(up, dtype=np.float64)
        self.normal = np.asarray(normal, dtype=np.float64)
        self.front_center = self.center + self.normal * depth / 2
        self.hole_offsets = np.asarray(hole_offsets, dtype=np.float64)
        self.hole_radius = float(hole_radius)
        self.hole_ids = np.asarray(hole_ids, dtype=np.int32)
        self.hole_color = np.array(hole_color, dtype=np.float32)

    def surface(self, p, d, tex):
        n, alb, ids = super().surface(p, d, tex)
        idx, sign, _ = self._face(p)
        front = (idx == 2) & (sign > 0)
        if front.any() and self.hole_offsets.size:
            q = p[front] - self.front_center
            s = q @ self.axis_dir
            u = q @ self.up
            d2 = (s[:, None] - self.hole_offsets[None, :]) ** 2 + u[:, None] ** 2  # (M, H)
            k = np.argmin(d2, axis=1)
            inhole = d2[np.arange(len(k)), k] < self.hole_radius**2
            sel = np.flatnonzero(front)[inhole]
            ids[sel] = self.hole_ids[k[inhole]]
            alb[sel] = self.hole_color
            n[sel] = -d[sel]  # the interior: faces the viewer, unlit by the sun below
        return n, alb, ids

    def through_holes(self, p: np.ndarray, d: np.ndarray, ids: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Follow rays that entered a hole on the front face.

        Args:
            p: ``(M, 3)`` entry points on the front face; d: ``(M, 3)`` directions; ids: ``(M,)`` hole ids.

        Returns:
            ``through`` ``(M,)`` bool (the ray leaves through the back face), ``exit`` ``(M, 3)`` the
            points where they leave (valid where ``through``), ``wall`` ``(M,)`` bool (it meets the
            hole's cylindrical wall first).
        """
        k = np.searchsorted(self.hole_ids, ids)  # hole ids are ascending
        q = p - self.front_center
        s = q @ self.axis_dir - self.hole_offsets[k]
        u = q @ self.up
        ds = d @ self.axis_dir
        du = d @ self.up
        dn = d @ self.normal  # < 0: going into the arm
        depth = 2.0 * self.halves[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_back = np.where(dn < -1e-12, -depth / dn, np.inf)
            a = ds * ds + du * du
            b = 2.0 * (s * ds + u * du)
            c = s * s + u * u - self.hole_radius**2  # <= 0: starts inside the hole
            disc = np.maximum(b * b - 4.0 * a * c, 0.0)
            t_wall = np.where(a > 1e-15, (-b + np.sqrt(disc)) / (2.0 * a), np.inf)
        through = t_back <= t_wall
        exit_pts = p + np.where(np.isfinite(t_back), t_back, 0.0)[:, None] * d
        return through, exit_pts, ~through


class Ellipsoid(Shape):
    """An axis-aligned ellipsoid (a tree crown), with a bumpy look from its texture."""

    def __init__(self, center, radii, material: Material, obj: int = 0):
        self.center = np.asarray(center, dtype=np.float64)
        self.radii = np.asarray(radii, dtype=np.float64)
        self.material, self.obj = material, obj
        self.aabb = (self.center - self.radii, self.center + self.radii)

    def intersect(self, o, d):
        oc = (o - self.center) / self.radii
        dd = d / self.radii
        A = np.einsum("ij,ij->i", dd, dd)
        B = 2.0 * (oc * dd).sum(-1)
        C = (oc * oc).sum(-1) - 1.0
        disc = B * B - 4 * A * C
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t1 = (-B - sq) / (2 * A)
        t2 = (-B + sq) / (2 * A)
        t = np.where(t1 > _EPS, t1, np.where(t2 > _EPS, t2, _INF))
        return np.where(ok, t, _INF)

    def surface(self, p, d, tex):
        q = (p - self.center) / self.radii
        n = q / self.radii
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        s = np.arctan2(q[:, 1], q[:, 0]) * self.radii[:2].mean()
        t = q[:, 2] * self.radii[2]
        alb = self.material.albedo(tex, s, t)
        # bumpy foliage: perturb the normal with the texture
        bump = tex.sample(s * 40.0 + 11.0, t * 40.0 + 5.0)[:, None]
        n = n + 0.5 * bump * np.array([0.6, -0.5, 0.6])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return n, alb, np.full(len(p), self.obj, dtype=np.int32)


# ---------------------------------------------------------------------------------------------- tracer
class _Bins:
    """2-D points in a uniform grid of cells, for fast box queries (ray culling)."""

    def __init__(self, xy: np.ndarray, cells: int = 64):
        self.xy = xy
        self.g = cells
        finite = np.isfinite(xy).all(axis=1)
        self.lo = xy[finite].min(axis=0) if finite.any() else np.zeros(2)
        hi = xy[finite].max(axis=0) if finite.any() else np.ones(2)
        self.step = np.maximum(hi - self.lo, 1e-9) / cells
        c = np.clip(((np.where(finite[:, None], xy, self.lo) - self.lo) / self.step).astype(np.int64), 0, cells - 1)
        cid = c[:, 1] * cells + c[:, 0]
        self.order = np.argsort(cid, kind="stable")
        self.starts = np.searchsorted(cid[self.order], np.arange(cells * cells + 1))

    def query(self, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        """Indices of the points in ``[x0, x1] x [y0, y1]``."""
        g = self.g
        cx0, cy0 = np.floor((np.array([x0, y0]) - self.lo) / self.step).astype(np.int64)
        cx1, cy1 = np.floor((np.array([x1, y1]) - self.lo) / self.step).astype(np.int64)
        if cx1 < 0 or cy1 < 0 or cx0 >= g or cy0 >= g:
            return np.zeros(0, dtype=np.int64)
        cx0, cy0, cx1, cy1 = max(cx0, 0), max(cy0, 0), min(cx1, g - 1), min(cy1, g - 1)
        parts = [self.order[self.starts[cy * g + cx0]:self.starts[cy * g + cx1 + 1]] for cy in range(cy0, cy1 + 1)]
        idx = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        if idx.size:
            q = self.xy[idx]
            idx = idx[(q[:, 0] >= x0) & (q[:, 0] <= x1) & (q[:, 1] >= y0) & (q[:, 1] <= y1)]
        return idx


def _union(parts: list[np.ndarray], n: int) -> np.ndarray:
    """Sorted union of index arrays into ``range(n)`` (a mark table: no sort)."""
    if len(parts) == 1:
        return parts[0]
    mark = np.zeros(n, dtype=bool)
    for p in parts:
        mark[p] = True
    return np.flatnonzero(mark)


def _corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _shape_boxes(shape: Shape) -> list | None:
    """The axis-aligned boxes that bound ``shape`` (one per part), or ``None`` when it is unbounded."""
    if hasattr(shape, "boxes"):
        return shape.boxes()
    return [shape.aabb] if shape.aabb is not None else None


class PinholeCuller:
    """Culls rays from one common origin: each shape's boxes are projected onto the plane z = 1 of a
    frame looking along ``axis``; only rays whose direction falls in the projected box are tested.

    Args:
        origin: ``(3,)`` common ray origin, world frame.
        world2cam: ``(3, 3)`` rotation world -> a frame in which every ray has z > 0.
        d: ``(N, 3)`` ray directions, world frame.
    """

    def __init__(self, origin: np.ndarray, world2cam: np.ndarray, d: np.ndarray, bins: _Bins | None = None):
        self.origin, self.R = origin, world2cam
        if bins is None:
            dc = d @ world2cam.T
            bins = _Bins(dc[:, :2] / dc[:, 2:3])
        self.bins = bins
        self.n = len(d)

    def candidates(self, shape: Shape) -> np.ndarray | None:
        boxes = _shape_boxes(shape)
        if boxes is None:
            return None
        out = []
        for lo, hi in boxes:
            pc = (_corners(lo, hi) - self.origin) @ self.R.T
            if (pc[:, 2] < 1e-3).any():
                if (pc[:, 2] < 1e-3).all():
                    continue
                return None
            xy = pc[:, :2] / pc[:, 2:3]
            out.append(self.bins.query(xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max()))
        if not out:
            return np.zeros(0, dtype=np.int64)
        return _union(out, self.n)


class SunCuller:
    """Culls parallel shadow rays (points ``p`` towards ``sun_dir``) by orthographic projection."""

    def __init__(self, p: np.ndarray, sun_dir: np.ndarray):
        s = sun_dir / np.linalg.norm(sun_dir)
        ref = np.array([1.0, 0.0, 0.0]) if abs(s[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(s, ref)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(s, e1)
        self.P = np.stack([e1, e2, s])
        q = p @ self.P.T
        self.depth = q[:, 2]
        self.bins = _Bins(q[:, :2])

    def candidates(self, shape: Shape) -> np.ndarray | None:
        boxes = _shape_boxes(shape)
        if boxes is None:
            return None
        out = []
        for lo, hi in boxes:
            q = _corners(lo, hi) @ self.P.T
            idx = self.bins.query(q[:, 0].min(), q[:, 1].min(), q[:, 0].max(), q[:, 1].max())
            out.append(idx[self.depth[idx] < q[:, 2].max()])
        return _union(out, len(self.depth))


def trace(shapes: list[Shape], o: np.ndarray, d: np.ndarray, any_hit: bool = False, culler=None
          ) -> tuple[np.ndarray, np.ndarray]:
    """First hit of each ray among ``shapes``.

    Args:
        shapes: the scene.
        o: ``(N, 3)`` origins, or ``(3,)`` one origin for all; d: ``(N, 3)`` unit directions, world frame.
        any_hit: stop at the first shape hit (shadow rays); the index is then not the nearest.
        culler: a :class:`PinholeCuller` / :class:`SunCuller` for these rays, or ``None`` (test all).

    Returns:
        ``t`` ``(N,)`` float64 (``inf`` = no hit) and the index of the shape hit ``(N,)`` int (-1 = none).
    """
    n = len(d)
    t_best = np.full(n, _INF)
    which = np.full(n, -1, dtype=np.int64)
    for k, shape in enumerate(shapes):
        sel = culler.candidates(shape) if culler is not None else None
        if sel is None:
            sel = np.arange(n)
        if any_hit and sel.size:
            sel = sel[which[sel] < 0]
        if sel.size == 0:
            continue
        t = shape.intersect(o[sel] if o.ndim == 2 else o, d[sel])
        better = t < t_best[sel]
        idx = sel[better]
        t_best[idx] = t[better]
        which[idx] = k
    return t_best, which


@dataclass
class Lighting:
    """Sun and sky, world frame.

    Attributes:
        sun_dir: ``(3,)`` unit vector towards the sun.
        sun: sun irradiance (relative).
        ambient: sky irradiance (relative).
        sky_zenith, sky_horizon: ``(3,)`` linear RGB radiance of the sky.
        exposure: multiplies the linear image before the display gamma.
        clouds: amount of cloud texture on the sky, 0..1.
    """

    sun_dir: np.ndarray
    sun: float
    ambient: float
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    exposure: float = 1.0
    clouds: float = 0.3


def shade_rays(shapes: list[Shape], light: Lighting, tex: Texture, o: np.ndarray, d: np.ndarray,
               culler: PinholeCuller | None = None, depth: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear RGB radiance, object id and hit distance of each ray.

    ``culler`` (for rays from one origin) speeds up the primary trace; shadow rays are culled with a
    :class:`SunCuller`. A ray that enters a cross-arm hole sees the hole's wall (dark: no sun, a quarter
    of the sky light) or, when it leaves through the back face, whatever lies behind (traced again,
    ``depth`` counts the bounces); its id stays the hole's.

    Returns:
        ``(N, 3)`` float32 radiance (before exposure), ``(N,)`` int32 ids, ``(N,)`` float64 distance
        along the ray (``inf`` for sky).
    """
    t, which = trace(shapes, o, d, culler=culler)
    n_rays = len(d)
    rgb = np.zeros((n_rays, 3), dtype=np.float32)
    ids = np.zeros(n_rays, dtype=np.int32)
    sky = which < 0
    if sky.any():
        dz = np.clip(d[sky, 2], -0.2, 1.0)
        w = np.clip(dz, 0.0, 1.0) ** 0.6
        col = light.sky_horizon[None, :] * (1 - w[:, None]) + light.sky_zenith[None, :] * w[:, None]
        if light.clouds > 0:
            z = np.maximum(d[sky, 2], 0.12)  # a cloud layer; it fades out towards the horizon
            cu, cv = d[sky, 0] / z, d[sky, 1] / z
            c = tex.sample(cu * 60.0 + 91.0, cv * 60.0 + 13.0)
            fade = np.clip((d[sky, 2] - 0.02) / 0.2, 0.0, 1.0).astype(np.float32)
            cloud = np.clip(0.5 + 0.35 * c, 0.0, 1.0) * light.clouds * fade
            col = col * (1 - cloud[:, None]) + np.float32(0.95) * cloud[:, None] * light.sky_horizon.max()
        rgb[sky] = col.astype(np.float32)
    hit = np.flatnonzero(~sky)
    if hit.size == 0:
        return rgb, ids, t
    p = (o[hit] if o.ndim == 2 else o) + t[hit, None] * d[hit]
    normals = np.empty((hit.size, 3))
    albedo = np.empty((hit.size, 3), dtype=np.float32)
    wh = which[hit]
    dim = np.ones(hit.size, dtype=np.float32)  # sky visibility (1 on open surfaces)
    seen_through: list[tuple[np.ndarray, np.ndarray]] = []
    for k in np.unique(wh):
        m = wh == k
        nk, ak, ik = shapes[k].surface(p[m], d[hit[m]], tex)
        normals[m], albedo[m] = nk, ak
        ids[hit[m]] = ik
        shape = shapes[k]
        if isinstance(shape, CrossarmBox) and shape.hole_ids.size and depth < 2:
            sub = np.flatnonzero(m)
            inhole = np.isin(ik, shape.hole_ids)
            if inhole.any():
                hs = sub[inhole]
                through, exit_pts, wall = shape.through_holes(p[hs], d[hit[hs]], ik[inhole])
                # the hole's wall: the arm's own material, deep in a narrow bore: little sky, no sun
                albedo[hs[wall]] = shape.material.color.astype(np.float32) * 0.6
                dim[hs] = 0.25
                if through.any():
                    seen_through.append((hs[through], exit_pts[through]))
    # normals face the viewer
    flip = np.einsum("ij,ij->i", normals, d[hit]) > 0
    normals[flip] *= -1
    cos_sun = normals @ light.sun_dir
    cos_sun[dim < 1] = 0.0
    lit = np.zeros(hit.size, dtype=np.float32)
    cand = np.flatnonzero(cos_sun > 0)
    if cand.size:
        occluders = [s for s in shapes if s.casts_shadow]
        so = p[cand] + normals[cand] * 2e-4
        sd = np.broadcast_to(light.sun_dir, (cand.size, 3)).copy()
        ts, _ = trace(occluders, so, sd, any_hit=True, culler=SunCuller(so, light.sun_dir))
        lit[cand] = np.where(np.isinf(ts), cos_sun[cand], 0.0)
    # sky light: more from above than from below
    sky_k = 0.75 + 0.25 * normals[:, 2]
    irr = light.ambient * sky_k.astype(np.float32) * dim + light.sun * lit
    rgb[hit] = albedo * irr[:, None]
    for rows, exit_pts in seen_through:  # what is behind the arm, seen through its holes
        dd = d[hit[rows]]
        behind, _, _ = shade_rays(shapes, light, tex, exit_pts + dd * 1e-4, dd, None, depth + 1)
        rgb[hit[rows]] = behind
    return rgb, ids, t


# --------------------------------------------------------------------------------------- camera rays
def pixel_rays(K: np.ndarray, D: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unit ray directions in the camera frame for pixels ``uv`` ``(N, 2)`` of a distorted camera."""
    pts = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    xy = cv2.undistortPoints(pts, K, D, criteria=crit).reshape(-1, 2)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


_RAY_CACHE: dict = {}


def _cached_rays(K: np.ndarray, D: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, _Bins]:
    """Camera-frame rays of every pixel centre, ``(H*W, 3)`` (row-major pixels), and their culling
    bins, cached per camera."""
    key = (np.asarray(K, np.float64).tobytes(), np.asarray(D, np.float64).tobytes(), tuple(size))
    hit = _RAY_CACHE.get(key)
    if hit is None:
        w, h = size
        vv, uu = np.mgrid[0:h, 0:w]
        uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
        rays = pixel_rays(K, D, uv)
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        hit = _RAY_CACHE[key] = (rays, _Bins(rays[:, :2] / rays[:, 2:3]))
    return hit


def render_view(shapes: list[Shape], light: Lighting, tex: Texture, K: np.ndarray, D: np.ndarray,
                cam2world_R: np.ndarray, cam_center_w: np.ndarray, size: tuple[int, int],
                supersample: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Render one camera.

    Args:
        K, D: the camera's intrinsics and distortion (OpenCV model).
        cam2world_R: ``(3, 3)`` rotation camera -> world; cam_center_w: ``(3,)`` camera centre, world.
        size: ``(width, height)``.

    Returns:
        Linear RGB radiance ``(H, W, 3)`` float32 (before exposure) and the object-id image
        ``(H, W)`` int32 of the ray through each pixel centre.
    """
    w, h = size
    rays_cam, bins = _cached_rays(K, D, size)
    d = rays_cam @ cam2world_R.T
    o = np.asarray(cam_center_w, dtype=np.float64)
    world2cam = cam2world_R.T
    rgb, ids, _ = shade_rays(shapes, light, tex, o, d, PinholeCuller(cam_center_w, world2cam, d, bins))
    rgb = rgb.reshape(h, w, 3)
    ids = ids.reshape(h, w)
    if supersample:
        edge = np.zeros((h, w), dtype=bool)
        dv = ids[1:, :] != ids[:-1, :]
        du = ids[:, 1:] != ids[:, :-1]
        edge[1:, :] |= dv
        edge[:-1, :] |= dv
        edge[:, 1:] |= du
        edge[:, :-1] |= du
        er, ec = np.nonzero(edge)
        if er.size:
            offs = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]])
            base = np.stack([ec, er], axis=1).astype(np.float64)
            sub = (base[:, None, :] + offs[None, :, :]).reshape(-1, 2)
            ds = pixel_rays(K, D, sub) @ cam2world_R.T
            os_ = np.asarray(cam_center_w, dtype=np.float64)
            rs, _, _ = shade_rays(shapes, light, tex, os_, ds, PinholeCuller(cam_center_w, world2cam, ds))
            rgb[er, ec] = rs.reshape(-1, 4, 3).mean(axis=1)
    return rgb, ids


def finish_image(rgb: np.ndarray, light: Lighting, rng: np.random.Generator, bit_depth: int = 8,
                 blur_sigma: float = 0.5, noise: float = 0.01, jpeg_quality: int | None = None) -> np.ndarray:
    """Camera response: exposure, gamma 1/2.2, blur, noise, quantisation, optional JPEG.

    Args:
        rgb: ``(H, W, 3)`` float32 linear radiance.
        bit_depth: 8 (uint8, 0..255) or 16 (uint16 holding 10-bit raw values 0..1023).
        noise: std of the sensor noise at full scale (signal-dependent: ``noise * sqrt(0.2 + v)``).

    Returns:
        ``(H, W, 3)`` BGR image, uint8 or uint16.
    """
    x = np.clip(rgb * np.float32(light.exposure), 0.0, None)
    x = np.power(np.minimum(x, 4.0) + 1e-8, np.float32(1 / 2.2))
    if blur_sigma > 0:
        x = cv2.GaussianBlur(x, (0, 0), blur_sigma)
    x = x + rng.standard_normal(x.shape).astype(np.float32) * np.float32(noise) * np.sqrt(0.2 + np.clip(x, 0, 1))
    x = np.clip(x, 0.0, 1.0)
    bgr = x[:, :, ::-1]
    if bit_depth == 16:
        return np.ascontiguousarray(np.round(bgr * 1023.0).astype(np.uint16))
    out = np.ascontiguousarray(np.round(bgr * 255.0).astype(np.uint8))
    if jpeg_quality is not None:
        ok, enc = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if ok:
            out = cv2.imdecode(enc, cv2.IMREAD_COLOR)
    return out
