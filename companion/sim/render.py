"""The synthetic D455: analytic ray casting of a ground plane, conductors and splicing sleeves in numpy.

Rays are cast per pixel with camera-frame direction (x_n, y_n, 1), so the ray parameter of a hit *is* the
depth Z along the optical axis, which is what a D455 aligned depth image holds.

Scene (local NED, metres): a horizontal ground plane at ``ground_z_ned_m`` with a procedural texture,
horizontal conductors (long cylinders), and sleeves (finite metallic cylinders coaxial with a conductor).
Depth error model (``DepthModel``): noise sigma = k * Z^2 (k = 0.005 /m gives 2 % RMS at 4 m), part white and
part spatially correlated, no data below ``min_depth_m`` or beyond ``max_depth_m``, dropouts on thin
surfaces (projected diameter below a few pixels), on specular highlights, at depth edges, and speckle, and
none outside the depth camera's field of view (the bands along the image edges, the left and right ones wider
for near surfaces: ``DepthModel.depth_hfov_deg``).
Image effects: exposure gain, Gaussian blur, colour noise, fog.
Anti-aliasing (``ImageEffects.psf_sigma_px``): the colour of a conductor or sleeve is its pixel coverage under
a Gaussian point-spread function (the lens and the pixel's own area), computed analytically from the ray's
closest approach to the cylinder's axis, so a conductor thinner than a pixel renders as a continuous faint
line, not as the broken dashes a pixel-centre ray cast gives (which look like sleeves). Depth, the object
mask and the ground truth stay pixel-centre hits; fog is applied per surface before the layers are blended.

Ground truth per sleeve: the minimum-area rectangle of its *visible* silhouette (``OrientedBox``), the visible
fraction (visible pixels over the pixels of its unoccluded, unclipped silhouette, computed by extending the
ray grid beyond the image over the sleeve's projected bounds), and its true pose.

Everything is deterministic for a given (renderer seed, frame seq).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from companion.domain import CameraIntrinsics, OrientedBox, RGBDFrame, Vec3
from companion.sim.scenario import Run
from companion.sim.textures import GROUND_STYLES, make_ground_texture

__all__ = [
    "RENDERER_VERSION",
    "ConductorGeom",
    "DepthModel",
    "ImageEffects",
    "RenderResult",
    "Renderer",
    "SceneSpec",
    "SleeveGeom",
    "SleeveTruth",
    "d455_intrinsics",
    "random_scene",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

_FOG_BGR = (200.0, 200.0, 200.0)

# Bumped when the same (seed, frame) renders differently, so a data set directory is never a mix of two
# renderers (``companion dataset synth`` refuses to add frames to a set made by another one).
# 2: anti-aliased conductors and sleeves (``ImageEffects.psf_sigma_px``), fog per surface.
# 3: the anti-aliased sleeve ends where its mask ends (the front surface point, not the axis' closest
#    approach), the PSF its width in pixels across the whole image, the line distance without cancellation.
RENDERER_VERSION = 3


def _erf(x: F32) -> F32:
    """Vectorised error function (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7): numpy has none."""
    ax = np.abs(x)
    t = np.float32(1.0) / (np.float32(1.0) + np.float32(0.3275911) * ax)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    y = np.float32(1.0) - poly * np.exp(-ax * ax)
    return np.asarray(np.sign(x) * y, dtype=np.float32)


def _gauss_interval(lo: F32, hi: F32, sigma: F32) -> F32:
    """Mass of a zero-mean Gaussian of std ``sigma`` on the interval [lo, hi]."""
    k = np.float32(1.0 / math.sqrt(2.0)) / sigma
    return np.asarray(0.5 * (_erf(hi * k) - _erf(lo * k)), dtype=np.float32)


@dataclass(frozen=True, eq=False)
class _Hits:
    """A cylinder cast over a pixel window: ``depth`` of the pixel-centre hit (inf = miss), the depth and
    axial coordinate to shade with (the hit, else the front surface point, which is the ray's closest
    approach to the axis where the ray passes outside the radius; inf where the coverage is nil) and the
    pixel coverage in [0, 1]."""
    depth: F32
    t_paint: F32
    s_paint: F32
    coverage: F32


def d455_intrinsics(width_px: int = 848, height_px: int = 480) -> CameraIntrinsics:
    """D455-like colour intrinsics: about 90 deg horizontal field of view at 848x480."""
    return CameraIntrinsics.from_hfov(width_px, height_px, 90.0)


@dataclass(frozen=True)
class SleeveGeom:
    p_ned_m: Vec3
    yaw_rad: float  # heading of the axis (horizontal)
    length_m: float = 0.6
    diameter_m: float = 0.06

    @property
    def axis_ned(self) -> Vec3:
        return (math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0)


@dataclass(frozen=True)
class ConductorGeom:
    p_ned_m: Vec3  # a point on the axis
    yaw_rad: float
    diameter_m: float = 0.03
    half_length_m: float = 80.0


@dataclass(frozen=True)
class DepthModel:
    noise_k_per_m: float = 0.005  # sigma = k * Z^2
    correlated_fraction: float = 0.6  # share of the variance that is spatially smooth
    min_depth_m: float = 0.5
    max_depth_m: float = 10.0
    thin_px: float = 3.0  # surfaces narrower than this (projected) drop out often
    thin_dropout: float = 0.6
    specular_dropout: float = 0.5
    edge_dropout: float = 0.35
    speckle_dropout: float = 0.01
    # Where aligned depth has no data at all. D455 datasheet: depth FOV 87 x 58 deg against the colour
    # stream's 90 deg across. The left imager is the stereo reference, so a point the right imager
    # (``stereo_baseline_m`` to its right) cannot see has no depth: the "left invalid band", left of
    # normalised x = -tan(hfov/2) + baseline / Z in the left imager. The colour camera sits
    # ``color_offset_m`` right of the left imager (realsense-ros's D455 description: 59 mm), so after
    # aligning depth to colour (x_colour = x_left - offset / Z) the left band's inner edge lies at
    # -tan(hfov/2) + (baseline - offset) / Z and the right one at tan(hfov/2) - offset / Z. (The occlusion
    # shadows that parallax casts behind near objects are not modelled.) None: depth everywhere.
    depth_hfov_deg: float | None = 87.0
    depth_vfov_deg: float | None = 58.0
    stereo_baseline_m: float = 0.095
    color_offset_m: float = 0.059


@dataclass(frozen=True)
class ImageEffects:
    exposure_gain: float = 1.0
    blur_sigma_px: float = 0.0
    color_noise_sigma: float = 2.0
    # point-spread function of the lens and pixel for the cylinders' coverage; 0 = hard pixel-centre hits
    psf_sigma_px: float = 0.5


@dataclass(frozen=True)
class SceneSpec:
    sleeves: tuple[SleeveGeom, ...]
    conductors: tuple[ConductorGeom, ...]
    ground: str = "farmland"
    ground_z_ned_m: float = 0.0
    sun_dir_ned: Vec3 = (0.3, 0.2, -0.93)  # unit vector toward the sun (up = -z)
    fog_visibility_m: float = math.inf  # distance at which fog hides ~95 % of the scene
    seed: int = 0
    texture_m_per_px: float = 0.03
    sleeve_albedo_bgr: Vec3 = (175.0, 178.0, 182.0)
    conductor_albedo_bgr: Vec3 = (120.0, 122.0, 125.0)

    @staticmethod
    def from_run(run: Run, ground_z_ned_m: float = 0.0) -> SceneSpec:
        s = run.sleeve
        sleeve = SleeveGeom(s.position_ned_m, s.yaw_rad, s.length_m, s.diameter_m)
        axis = np.array(sleeve.axis_ned)
        right = np.array([-axis[1], axis[0], 0.0])
        conductors = [ConductorGeom(s.position_ned_m, s.yaw_rad, run.conductor.diameter_m)]
        for off in run.conductor.extra_offsets_m:
            p = np.asarray(s.position_ned_m) + off * right
            conductors.append(ConductorGeom((float(p[0]), float(p[1]), float(p[2])), s.yaw_rad,
                                            run.conductor.diameter_m))
        return SceneSpec((sleeve,), tuple(conductors), ground=run.ground, ground_z_ned_m=ground_z_ned_m,
                         seed=run.seed)


def random_scene(rng: np.random.Generator, with_sleeve: bool = True) -> SceneSpec:
    """A varied scene for training data: ground style, sleeve size and yaw, extra conductors, sun, fog."""
    yaw = float(rng.uniform(-math.pi, math.pi))
    height = float(rng.uniform(8.0, 25.0))
    p = (float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)), -height)
    length = float(rng.uniform(0.4, 0.9))
    diameter = float(rng.uniform(0.045, 0.08))
    cond_d = float(rng.uniform(0.02, min(0.04, diameter * 0.75)))
    axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([-axis[1], axis[0], 0.0])
    conductors = [ConductorGeom(p, yaw, cond_d)]
    n_extra = int(rng.choice([0, 0, 1, 2, 3]))
    for _ in range(n_extra):
        off = float(rng.choice([-1, 1]) * rng.uniform(0.4, 4.0))
        q = np.asarray(p) + off * right + np.array([0.0, 0.0, float(rng.uniform(-0.5, 0.5))])
        conductors.append(ConductorGeom((float(q[0]), float(q[1]), float(q[2])), yaw, cond_d))
    sleeves = (SleeveGeom(p, yaw, length, diameter),) if with_sleeve else ()
    el = float(rng.uniform(math.radians(20), math.radians(85)))
    az = float(rng.uniform(-math.pi, math.pi))
    sun = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el))
    fog = math.inf if rng.random() < 0.6 else float(rng.uniform(15.0, 80.0))
    grey = float(rng.uniform(140, 215))
    return SceneSpec(sleeves, tuple(conductors), ground=str(rng.choice(GROUND_STYLES)), sun_dir_ned=sun,
                     fog_visibility_m=fog, seed=int(rng.integers(0, 2**31 - 1)),
                     sleeve_albedo_bgr=(grey, grey + 3, grey + 6))


@dataclass(frozen=True)
class SleeveTruth:
    box: OrientedBox | None  # min-area rectangle of the visible silhouette; None if nothing visible
    visible_fraction: float
    mask_px: int
    p_ned_m: Vec3
    yaw_rad: float
    length_m: float
    diameter_m: float


@dataclass(frozen=True, eq=False)
class RenderResult:
    frame: RGBDFrame
    truth: tuple[SleeveTruth, ...]
    true_depth_m: F32 = field(repr=False)  # noise-free Z (0 = sky), for tests and evaluation


@dataclass
class _Cyl:
    c: F64
    a: F64
    r: float
    half_len: float
    albedo: F64
    is_sleeve: bool


class Renderer:
    """Renders ``SceneSpec`` from camera poses. Construct once per scene (textures are built here)."""

    def __init__(self, scene: SceneSpec, intrinsics: CameraIntrinsics | None = None, seed: int = 0,
                 depth_model: DepthModel | None = None, effects: ImageEffects | None = None) -> None:
        self.scene = scene
        self.K = intrinsics or d455_intrinsics()
        self.seed = seed
        self.depth_model = depth_model or DepthModel()
        self.effects = effects or ImageEffects()
        self._texture = make_ground_texture(scene.ground, scene.seed)
        w, h = self.K.width_px, self.K.height_px
        self._xn = ((np.arange(w, dtype=np.float32) - self.K.cx_px) / self.K.fx_px).astype(np.float32)
        self._yn = ((np.arange(h, dtype=np.float32) - self.K.cy_px) / self.K.fy_px).astype(np.float32)
        sun = np.asarray(scene.sun_dir_ned, dtype=np.float64)
        self._sun = sun / np.linalg.norm(sun)
        # Noise banks: drawing ~1.6 M Gaussians per frame costs ~15 ms, so frames take shifted windows of
        # banks drawn once (still deterministic per (seed, seq), and uncorrelated between nearby shifts).
        bank_rng = np.random.default_rng([seed, 0x5EED])
        self._pad = 64
        self._color_bank = bank_rng.standard_normal((h + self._pad, w + self._pad, 3), dtype=np.float32)
        self._depth_bank = bank_rng.standard_normal((h + self._pad, w + self._pad), dtype=np.float32)
        self._cyls: list[_Cyl] = []
        for s in scene.sleeves:
            self._cyls.append(_Cyl(np.asarray(s.p_ned_m, float), np.asarray(s.axis_ned, float), s.diameter_m / 2,
                                   s.length_m / 2, np.asarray(scene.sleeve_albedo_bgr, float), True))
        for c in scene.conductors:
            a = np.array([math.cos(c.yaw_rad), math.sin(c.yaw_rad), 0.0])
            self._cyls.append(_Cyl(np.asarray(c.p_ned_m, float), a, c.diameter_m / 2, c.half_length_m,
                                   np.asarray(scene.conductor_albedo_bgr, float), False))

    # ------------------------------------------------------------------------------------------ geometry

    def _project_bounds(self, cyl: _Cyl, R_cam_ned: F64, p_cam: F64, margin_px: int = 0
                        ) -> tuple[int, int, int, int] | None:
        """Pixel bounds (u0, v0, u1, v1) of a cylinder's projection plus ``margin_px``, unclipped; None if not
        in front."""
        a = cyl.a
        perp1 = np.cross(a, [0.0, 0.0, 1.0])
        perp1 /= np.linalg.norm(perp1)
        perp2 = np.cross(a, perp1)
        pts = []
        for sa in (-1, 1):
            for s1 in (-1, 1):
                for s2 in (-1, 1):
                    pts.append(cyl.c + sa * cyl.half_len * a + cyl.r * (s1 * perp1 + s2 * perp2))
        pc = (R_cam_ned @ (np.asarray(pts) - p_cam).T).T
        z = pc[:, 2]
        if np.all(z <= 0.05):
            return None
        if np.any(z <= 0.05):  # straddles the camera plane: bounds are the whole (extended) image
            return (-self.K.width_px, -self.K.height_px, 2 * self.K.width_px, 2 * self.K.height_px)
        u = self.K.fx_px * pc[:, 0] / z + self.K.cx_px
        v = self.K.fy_px * pc[:, 1] / z + self.K.cy_px
        lim_u, lim_v = 3 * self.K.width_px, 3 * self.K.height_px
        m = margin_px
        return (int(max(math.floor(u.min()) - 1 - m, -lim_u)), int(max(math.floor(v.min()) - 1 - m, -lim_v)),
                int(min(math.ceil(u.max()) + 2 + m, lim_u)), int(min(math.ceil(v.max()) + 2 + m, lim_v)))

    def _cylinder_hits(self, cyl: _Cyl, R_ned_cam: F64, o: F64, u0: int, v0: int, u1: int, v1: int,
                       psf_sigma_px: float) -> _Hits:
        """Cast the cylinder over the pixel window: pixel-centre hits and, for ``psf_sigma_px`` > 0, the
        coverage of each pixel (Gaussian PSF across the axis at the ray-axis distance, times along it at the
        front surface point's axial coordinate)."""
        xn = ((np.arange(u0, u1, dtype=np.float32) - self.K.cx_px) / self.K.fx_px)[None, :]
        yn = ((np.arange(v0, v1, dtype=np.float32) - self.K.cy_px) / self.K.fy_px)[:, None]
        R = R_ned_cam.astype(np.float32)
        a = cyl.a.astype(np.float32)
        w = (o - cyl.c)
        wa = float(w @ cyl.a)
        w_perp = (w - wa * cyl.a).astype(np.float32)
        # ray direction components in NED; d = R @ (xn, yn, 1)
        ra = a @ R  # d.a = ra0*xn + ra1*yn + ra2
        rw = w_perp @ R
        da = ra[0] * xn + ra[1] * yn + ra[2]
        dw = rw[0] * xn + rw[1] * yn + rw[2]
        dd = xn * xn + yn * yn + 1.0  # |d|^2 (R orthonormal)
        A = dd - da * da
        B = 2.0 * dw
        Cw = float(w_perp @ w_perp)
        C = Cw - cyl.r * cyl.r
        disc = B * B - 4.0 * A * C
        hit = (disc >= 0) & (A > 1e-12)
        sq = np.sqrt(np.where(hit, disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-B - sq) / (2.0 * A)
            if C < 0:  # camera inside the cylinder's infinite extension: take the far root
                t = (-B + sq) / (2.0 * A)
        s = wa + t * da
        hit &= (t > 1e-3) & (np.abs(s) <= cyl.half_len)
        depth = np.where(hit, t, np.inf).astype(np.float32)
        if psf_sigma_px <= 0.0 or C < 0:
            cov = hit.astype(np.float32)
            return _Hits(depth, depth, s.astype(np.float32), cov)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # Closest approach of the ray to the axis line: t_c minimises |w_perp + t d_perp|^2 = A t^2 + B t
            # + |w_perp|^2. The signed distance between the two lines is D.m / sqrt(A), m = R^T (a x w)
            # (no cancellation, unlike |w_perp|^2 - B^2 / 4A in float32 at tens of metres).
            m = (R_ned_cam.T @ np.cross(cyl.a, w - wa * cyl.a)).astype(np.float32)
            num = m[0] * xn + m[1] * yn + m[2]
            rA = np.sqrt(np.maximum(A, 1e-12))
            delta = num / rA
            t_c = -dw / A
            # the front surface point (t_f = t_c where the ray passes outside the radius): its axial
            # coordinate is the one the pixel-centre hit tests, so the blurred ends sit where the mask ends
            r = np.float32(cyl.r)
            t_f = t_c - np.sqrt(np.maximum(r * r - delta * delta, 0.0)) / rA
            s_f = wa + t_f * da
            # metres per pixel: the image gradients of the distance and of the axial coordinate (analytic)
            Ax, Ay = xn - da * ra[0], yn - da * ra[1]  # half the derivatives of A in x_n, y_n
            gdx = (m[0] - delta * Ax / rA) / rA / np.float32(self.K.fx_px)
            gdy = (m[1] - delta * Ay / rA) / rA / np.float32(self.K.fy_px)
            sc_x = (-(rw[0] * da + dw * ra[0]) + 2.0 * dw * da * Ax / A) / A / np.float32(self.K.fx_px)
            sc_y = (-(rw[1] * da + dw * ra[1]) + 2.0 * dw * da * Ay / A) / A / np.float32(self.K.fy_px)
            psf = np.float32(psf_sigma_px)
            sig_d = np.maximum(psf * np.sqrt(gdx * gdx + gdy * gdy), np.float32(1e-9))
            sig_s = np.maximum(psf * np.sqrt(sc_x * sc_x + sc_y * sc_y), np.float32(1e-9))
            h = np.float32(cyl.half_len)
            cov = (_gauss_interval(delta - r, delta + r, sig_d) * _gauss_interval(s_f - h, s_f + h, sig_s))
            ok = (A > 1e-12) & np.isfinite(cov) & (t_f > 1e-3)
        cov = np.where(ok & (cov > 1e-3), cov, 0.0).astype(np.float32)
        t_paint = np.where(hit, t, np.where(cov > 0, t_f, np.inf)).astype(np.float32)
        s_paint = np.where(hit, s, s_f).astype(np.float32)
        return _Hits(depth, t_paint, s_paint, cov)

    def _long_cylinder_hits(self, cyl: _Cyl, R_ned_cam: F64, o: F64, u0: int, v0: int, u1: int, v1: int,
                            psf_sigma_px: float) -> _Hits:
        """``_cylinder_hits`` for a long conductor, cast only in the tiles its projected band crosses.

        A conductor crossing the image covers a few percent of it; casting every pixel of its bounding box
        would dominate the frame time. The axis is sampled, projected, and each tile of a 16 x 12 grid is
        cast only if a projected axis segment passes within the band's half-width (plus the tile's
        half-diagonal) of its centre. Exactness is kept: a tile that is skipped cannot contain a hit.
        """
        depth = np.full((v1 - v0, u1 - u0), np.inf, np.float32)
        t_paint = np.full((v1 - v0, u1 - u0), np.inf, np.float32)
        axial = np.zeros((v1 - v0, u1 - u0), np.float32)
        cov = np.zeros((v1 - v0, u1 - u0), np.float32)
        out = _Hits(depth, t_paint, axial, cov)
        s = np.linspace(-cyl.half_len, cyl.half_len, 400)
        pts = cyl.c[None, :] + s[:, None] * cyl.a[None, :]
        pc = (R_ned_cam.T @ (pts - o).T).T
        z = pc[:, 2]
        near = 0.05
        # clip each consecutive segment to z > near
        p0, p1 = pc[:-1], pc[1:]
        z0, z1 = p0[:, 2], p1[:, 2]
        keep = (z0 > near) | (z1 > near)
        if not keep.any():
            return out
        p0, p1, z0, z1 = p0[keep], p1[keep], z0[keep], z1[keep]
        with np.errstate(divide="ignore", invalid="ignore"):
            tcut = np.clip((near - z0) / (z1 - z0), 0.0, 1.0)
        cross = p0 + tcut[:, None] * (p1 - p0)  # where the segment crosses the near plane
        p0 = np.where((z0 <= near)[:, None], cross, p0)
        p1 = np.where((z1 <= near)[:, None], cross, p1)
        K = self.K
        a_uv = np.stack([K.fx_px * p0[:, 0] / p0[:, 2] + K.cx_px, K.fy_px * p0[:, 1] / p0[:, 2] + K.cy_px], 1)
        b_uv = np.stack([K.fx_px * p1[:, 0] / p1[:, 2] + K.cx_px, K.fy_px * p1[:, 1] / p1[:, 2] + K.cy_px], 1)
        band = K.fx_px * cyl.r / np.minimum(p0[:, 2], p1[:, 2]) * 1.5 + 2.0 + 3.0 * psf_sigma_px
        del z
        nu, nv = 16, 12
        ue = np.linspace(u0, u1, nu + 1).round().astype(int)
        ve = np.linspace(v0, v1, nv + 1).round().astype(int)
        cu = (ue[:-1] + ue[1:]) / 2.0
        cv = (ve[:-1] + ve[1:]) / 2.0
        half_diag = 0.5 * np.hypot(np.diff(ue).max(), np.diff(ve).max())
        C = np.stack(np.meshgrid(cu, cv), -1).reshape(-1, 2)  # (T, 2)
        ab = b_uv - a_uv
        L2 = np.maximum((ab * ab).sum(1), 1e-12)
        t = np.clip(((C[:, None, :] - a_uv[None]) * ab[None]).sum(-1) / L2[None], 0.0, 1.0)
        closest = a_uv[None] + t[..., None] * ab[None]
        dist = np.sqrt(((C[:, None, :] - closest) ** 2).sum(-1)) - band[None]
        need = (dist.min(1) <= half_diag).reshape(nv, nu)
        for j, i in zip(*np.nonzero(need), strict=True):
            tu0, tu1, tv0, tv1 = ue[i], ue[i + 1], ve[j], ve[j + 1]
            hits = self._cylinder_hits(cyl, R_ned_cam, o, int(tu0), int(tv0), int(tu1), int(tv1), psf_sigma_px)
            win = (slice(tv0 - v0, tv1 - v0), slice(tu0 - u0, tu1 - u0))
            depth[win] = hits.depth
            t_paint[win] = hits.t_paint
            axial[win] = hits.s_paint
            cov[win] = hits.coverage
        return out

    def _outside_depth_fov(self, z: F32) -> npt.NDArray[np.bool_]:
        """Pixels the depth camera does not see (``DepthModel.depth_hfov_deg`` etc.): the bands along the
        colour image's edges, the left and right ones wider for nearer surfaces (no random draw)."""
        dm = self.depth_model
        H, W = z.shape
        out = np.zeros((H, W), bool)
        xn = self._xn[None, :]
        yn = self._yn[:, None]
        if dm.depth_vfov_deg is not None:
            out |= np.broadcast_to(np.abs(yn) > math.tan(math.radians(dm.depth_vfov_deg) / 2), (H, W))
        if dm.depth_hfov_deg is not None:
            th = math.tan(math.radians(dm.depth_hfov_deg) / 2)
            with np.errstate(divide="ignore"):
                inv_z = np.where(z > 0, np.float32(1.0) / z, np.float32(0.0))
            out |= ((xn < -th + np.float32(dm.stereo_baseline_m - dm.color_offset_m) * inv_z)
                    | (xn > th - np.float32(dm.color_offset_m) * inv_z))
        return out

    # ------------------------------------------------------------------------------------------- render

    def render(self, R_ned_cam: F64, p_ned_cam_m: F64 | Vec3, t_ns: int = 0, seq: int = 0,
               effects: ImageEffects | None = None) -> RenderResult:
        K = self.K
        H, W = K.height_px, K.width_px
        eff = effects or self.effects
        dm = self.depth_model
        rng = np.random.default_rng([self.seed, seq & 0xFFFFFFFF])
        R = np.asarray(R_ned_cam, dtype=np.float64)
        o = np.asarray(p_ned_cam_m, dtype=np.float64)
        R_cam_ned = R.T
        Rf = R.astype(np.float32)
        xn = self._xn[None, :]
        yn = self._yn[:, None]
        dz = Rf[2, 0] * xn + Rf[2, 1] * yn + Rf[2, 2]

        # ground plane
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = np.where(dz > 1e-6, np.float32(self.scene.ground_z_ned_m - o[2]) / dz,
                          np.float32(np.inf)).astype(np.float32, copy=False)
        tg[tg <= 0] = np.inf
        ground = np.isfinite(tg)
        tgf = np.where(ground, tg, 0.0).astype(np.float32)
        inv_res = np.float32(1.0 / self.scene.texture_m_per_px)
        gx = (np.float32(o[0]) + tgf * (Rf[0, 0] * xn + Rf[0, 1] * yn + Rf[0, 2])) * inv_res
        gy = (np.float32(o[1]) + tgf * (Rf[1, 0] * xn + Rf[1, 1] * yn + Rf[1, 2])) * inv_res
        tex = cv2.remap(self._texture, gy, gx,
                        interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        sun = self._sun
        lam_g = max(0.0, float(-sun[2]))  # ground normal is up (-z)
        color = tex.astype(np.float32) * np.float32(0.45 + 0.65 * lam_g)
        sky = np.array([235.0, 205.0, 170.0], np.float32)
        color[~ground] = sky
        depth = tg.copy()
        fog_vis = self.scene.fog_visibility_m
        fog_col = np.array(_FOG_BGR, np.float32)
        if math.isfinite(fog_vis):  # fog per surface: the ground and sky here, each cylinder as it is shaded
            dist = np.where(np.isfinite(depth), depth, 1e6) * np.sqrt(xn * xn + yn * yn + 1.0)
            keep = np.exp(-3.0 * dist / fog_vis)[..., None]
            color = color * keep + fog_col * (1.0 - keep)
        obj = np.full((H, W), -1, np.int16)
        thin = np.zeros((H, W), bool)
        spec_mask = np.zeros((H, W), bool)

        psf = float(eff.psf_sigma_px)
        margin = math.ceil(3.0 * psf) + 1 if psf > 0 else 0
        truths_full = [0] * len(self._cyls)
        # paint far to near (by the distance of the nearest surface of the axis' centre), so a partly covered
        # pixel blends over what lies behind it; coaxial sleeve over its conductor. Hits are z-buffered.
        order = sorted(range(len(self._cyls)),
                       key=lambda i: -(float(np.linalg.norm(self._cyls[i].c - o)) - self._cyls[i].r))
        for idx in order:
            cyl = self._cyls[idx]
            b = self._project_bounds(cyl, R_cam_ned, o, margin)
            if b is None:
                continue
            u0, v0, u1, v1 = b
            if not cyl.is_sleeve:  # conductors only matter inside the image
                u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
                if u0 >= u1 or v0 >= v1:
                    continue
            iu0, iv0, iu1, iv1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
            if cyl.is_sleeve and (iu0, iv0, iu1, iv1) != (u0, v0, u1, v1):
                # a clipped sleeve: its unclipped silhouette needs the hit count only, the image part coverage
                unclipped = self._cylinder_hits(cyl, R, o, u0, v0, u1, v1, 0.0)
                truths_full[idx] = int(np.isfinite(unclipped.depth).sum())
                if iu0 >= iu1 or iv0 >= iv1:
                    continue
                u0, v0, u1, v1 = iu0, iv0, iu1, iv1
                hits = self._cylinder_hits(cyl, R, o, u0, v0, u1, v1, psf)
            else:  # a sleeve inside the image, or a conductor (already clipped to it)
                cast = self._cylinder_hits if cyl.is_sleeve else self._long_cylinder_hits
                hits = cast(cyl, R, o, u0, v0, u1, v1, psf)
                truths_full[idx] = int(np.isfinite(hits.depth).sum())
            # paste the in-image part (u0..v1 is that part now)
            sub = hits.depth
            tsub = hits.t_paint
            cur = depth[iv0:iv1, iu0:iu1]
            paint = tsub < cur  # covered (at all) and in front of what is there
            front = sub < cur  # pixel-centre hits in front: depth, mask and truth
            if not paint.any():
                continue
            fy, fx = np.nonzero(paint)
            zf = tsub[fy, fx]
            sf = hits.s_paint[fy, fx]
            cov_f = hits.coverage[fy, fx]
            xs = self._xn[iu0 + fx]
            ys = self._yn[iv0 + fy]
            d_ned = np.stack([Rf[i, 0] * xs + Rf[i, 1] * ys + Rf[i, 2] for i in range(3)], axis=-1)
            p = o.astype(np.float32) + zf[:, None] * d_ned
            n = p - cyl.c.astype(np.float32) - sf[:, None] * cyl.a.astype(np.float32)
            n /= np.sqrt((n * n).sum(-1, keepdims=True)) + np.float32(1e-9)
            sun32 = sun.astype(np.float32)
            lam = np.clip(n @ sun32, 0.0, 1.0)
            view = -d_ned / np.sqrt((d_ned * d_ned).sum(-1, keepdims=True))
            hvec = view + sun32
            hvec /= np.sqrt((hvec * hvec).sum(-1, keepdims=True)) + 1e-9
            ndh = np.clip((n * hvec).sum(-1), 0.0, 1.0)
            shininess, ks = (60.0, 1.2) if cyl.is_sleeve else (20.0, 0.4)
            spec = ks * ndh**shininess
            # sky reflection on the metal: normals facing up see the bright sky
            env = np.clip(-n[:, 2], 0.0, 1.0) * (0.35 if cyl.is_sleeve else 0.1)
            shade = (0.3 + 0.6 * lam + env)[:, None] * cyl.albedo.astype(np.float32) + 255.0 * spec[:, None]
            if math.isfinite(fog_vis):
                keep_f = np.exp(-3.0 * zf * np.sqrt(xs * xs + ys * ys + 1.0) / fog_vis)[:, None]
                shade = shade * keep_f + fog_col * (1.0 - keep_f)
            gy_i, gx_i = iv0 + fy, iu0 + fx
            color[gy_i, gx_i] = cov_f[:, None] * shade + (1.0 - cov_f[:, None]) * color[gy_i, gx_i]
            # thin surfaces (projected diameter in pixels) and specular highlights lose depth
            is_hit = front[fy, fx]  # the painted pixels whose centre this cylinder wins (front <= paint)
            hy, hx = fy[is_hit], fx[is_hit]
            zh = sub[hy, hx]
            cur[hy, hx] = zh
            obj[iv0:iv1, iu0:iu1][hy, hx] = idx
            diam_px = (2 * cyl.r * K.fx_px) / np.maximum(zh, 1e-3)
            thin[iv0 + hy, iu0 + hx] = diam_px < dm.thin_px
            spec_mask[iv0 + hy, iu0 + hx] = spec[is_hit] > 0.6

        # ground truth for the sleeves
        truths = []
        for idx, cyl in enumerate(self._cyls):
            if not cyl.is_sleeve:
                continue
            sg = self.scene.sleeves[idx]
            mask = (obj == idx).astype(np.uint8)
            n_vis = int(mask.sum())
            box = None
            if n_vis > 0:
                pts = cv2.findNonZero(mask)
                rect = cv2.minAreaRect(pts)
                (cx, cy), (rw, rh), ang = rect
                # minAreaRect measures pixel centres; the silhouette covers whole pixels
                rect = ((cx, cy), (rw + 1.0, rh + 1.0), ang)
                box = OrientedBox.from_min_area_rect(rect)
            full = truths_full[idx]
            frac = float(min(1.0, n_vis / full)) if full > 0 else 0.0
            truths.append(SleeveTruth(box, frac, n_vis, sg.p_ned_m, sg.yaw_rad, sg.length_m, sg.diameter_m))

        true_depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)

        # image effects
        color *= eff.exposure_gain
        if eff.blur_sigma_px > 0.05:
            color = np.asarray(cv2.GaussianBlur(color, (0, 0), eff.blur_sigma_px), dtype=np.float32)
        if eff.color_noise_sigma > 0:
            oy, ox = (int(v) for v in rng.integers(0, self._pad, 2))
            color += self._color_bank[oy:oy + H, ox:ox + W] * eff.color_noise_sigma
        color_u8 = np.clip(color, 0, 255).astype(np.uint8)

        # depth error model
        z = true_depth
        sigma = dm.noise_k_per_m * z * z
        oy, ox = (int(v) for v in rng.integers(0, self._pad, 2))
        white = self._depth_bank[oy:oy + H, ox:ox + W]
        coarse = rng.standard_normal((H // 24 + 2, W // 24 + 2)).astype(np.float32)
        smooth = np.asarray(cv2.resize(coarse, (W, H), interpolation=cv2.INTER_LINEAR), dtype=np.float32)
        smooth /= np.float32(max(float(smooth.std()), 1e-6))
        cf = dm.correlated_fraction
        noisy = z + sigma * (math.sqrt(1 - cf) * white + math.sqrt(cf) * smooth)
        u = rng.random((H, W), dtype=np.float32)
        drop = (z < dm.min_depth_m) | (z > dm.max_depth_m) | (z <= 0)
        drop |= thin & (u < dm.thin_dropout)
        drop |= spec_mask & (u < dm.specular_dropout)
        # depth edges (stereo occlusion / matching failure)
        zz = np.where(z > 0, z, 100.0)
        gxe = np.abs(np.diff(zz, axis=1, prepend=zz[:, :1]))
        gye = np.abs(np.diff(zz, axis=0, prepend=zz[:1, :]))
        edge = (np.maximum(gxe, gye) > 0.05 * zz)
        drop |= edge & (u < dm.edge_dropout)
        drop |= rng.random((H, W), dtype=np.float32) < dm.speckle_dropout
        drop |= self._outside_depth_fov(z)
        depth_out = np.where(drop, 0.0, noisy).astype(np.float32)
        np.maximum(depth_out, 0.0, out=depth_out)

        frame = RGBDFrame(color_u8, depth_out, K, int(t_ns), int(seq))
        return RenderResult(frame, tuple(truths), true_depth)
