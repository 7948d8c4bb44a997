"""Pinhole cameras and the camera samplers used for training, evaluation and prompt rendering.

Convention (used everywhere in trellis2)
----------------------------------------
* **OpenCV camera frame**: x right, y down, z forward. A point's camera z is its depth.
* **Extrinsics** are world→camera ``[R | t]`` as a (4, 4) matrix: ``x_cam = R @ x_world + t``.
* **Intrinsics** are in pixels for the camera's ``(height, width)``: ``u = fx·x/z + cx``, ``v = fy·y/z + cy``.
* **Pixels**: pixel ``(row i, column j)`` covers ``[j, j+1] × [i, i+1]`` in image coordinates and is
  sampled at its centre ``(j + 0.5, i + 0.5)``. A centred principal point is ``(W/2, H/2)``. The rasterizer,
  :meth:`Camera.pixel_rays` (and so any ray-casting reference) use these same pixel centres.
* **FoV** is the full horizontal angle; pixels are square (``fy == fx``), so for a square image the
  vertical FoV is the same.
* **Look-at** cameras use world up +z (as the official SC-VAE training and evaluation cameras do).

A :class:`Camera` is a batch of ``B`` cameras sharing one image size; index it, ``len()`` it,
``Camera.cat`` several, ``.to(device)`` it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

__all__ = [
    "Camera",
    "look_at_extrinsics",
    "intrinsics_from_fov",
    "sample_training_cameras",
    "eval_cameras",
    "framed_eval_cameras",
    "sphere_directions",
    "sphere_cameras",
    "EVAL_YAWS_DEG",
]

EVAL_YAWS_DEG = (30.0, 120.0, 210.0, 300.0)


def _as_batch(x: Tensor | float | Sequence[float], n: int, *, device, dtype, name: str) -> Tensor:
    t = torch.as_tensor(x, device=device, dtype=dtype)
    if t.ndim == 0:
        t = t.expand(n)
    if t.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or shape ({n},), got {tuple(t.shape)}")
    return t.contiguous()


def intrinsics_from_fov(fov: Tensor | float, width: int, height: int, *, device=None, dtype=torch.float32) -> Tensor:
    """Pixel intrinsics (B, 3, 3) for a horizontal FoV in radians, square pixels, centred principal point."""
    fov = torch.as_tensor(fov, device=device, dtype=dtype)
    if fov.ndim == 0:
        fov = fov[None]
    if torch.any(fov <= 0) or torch.any(fov >= math.pi):
        raise ValueError(f"fov must lie in (0, pi) radians, got {fov.tolist()}")
    f = (width / 2.0) / torch.tan(fov / 2.0)
    k = torch.zeros(fov.shape[0], 3, 3, device=fov.device, dtype=dtype)
    k[:, 0, 0] = f
    k[:, 1, 1] = f
    k[:, 0, 2] = width / 2.0
    k[:, 1, 2] = height / 2.0
    k[:, 2, 2] = 1.0
    return k


def look_at_extrinsics(eye: Tensor, target: Tensor | None = None, up: Tensor | None = None) -> Tensor:
    """World→camera (B, 4, 4) OpenCV extrinsics of cameras at ``eye`` (B, 3) looking at ``target``.

    ``up`` defaults to +z. Where the view direction is (anti)parallel to ``up`` the +y axis is used as up
    instead, so the frame is always well defined.
    """
    eye = torch.as_tensor(eye)
    if eye.ndim == 1:
        eye = eye[None]
    if eye.ndim != 2 or eye.shape[1] != 3:
        raise ValueError(f"eye must be (B, 3), got {tuple(eye.shape)}")
    dtype, device = (eye.dtype if eye.is_floating_point() else torch.float32), eye.device
    eye = eye.to(dtype)
    target = torch.zeros(3, device=device, dtype=dtype) if target is None else torch.as_tensor(target, device=device, dtype=dtype)
    up = torch.tensor([0.0, 0.0, 1.0], device=device, dtype=dtype) if up is None else torch.as_tensor(up, device=device, dtype=dtype)
    target = target.expand_as(eye)
    up = up.expand_as(eye)
    forward = target - eye
    norm = forward.norm(dim=-1, keepdim=True)
    if torch.any(norm <= 0):
        raise ValueError("look_at: eye and target coincide")
    forward = forward / norm
    right = torch.linalg.cross(forward, up, dim=-1)
    degenerate = right.norm(dim=-1) < 1e-6 * up.norm(dim=-1).clamp_min(1e-30)
    if torch.any(degenerate):
        alt_up = torch.tensor([0.0, 1.0, 0.0], device=device, dtype=dtype).expand_as(eye)
        right = torch.where(degenerate[:, None], torch.linalg.cross(forward, alt_up, dim=-1), right)
    right = right / right.norm(dim=-1, keepdim=True)
    down = torch.linalg.cross(forward, right, dim=-1)
    rot = torch.stack([right, down, forward], dim=1)  # rows: camera axes in world coordinates
    ext = torch.zeros(eye.shape[0], 4, 4, device=device, dtype=dtype)
    ext[:, :3, :3] = rot
    ext[:, :3, 3] = -(rot @ eye[:, :, None])[:, :, 0]
    ext[:, 3, 3] = 1.0
    return ext


@dataclass(frozen=True)
class Camera:
    """A batch of pinhole cameras (OpenCV frame, world→camera extrinsics, pixel intrinsics).

    Attributes:
        extrinsics: (B, 4, 4) world→camera.
        intrinsics: (B, 3, 3) in pixels for an image of ``height × width``.
        near, far: (B,) clip distances along camera z; fragments outside ``[near, far]`` are clipped.
        width, height: image size in pixels the intrinsics refer to.
    """

    extrinsics: Tensor
    intrinsics: Tensor
    near: Tensor
    far: Tensor
    width: int
    height: int

    def __post_init__(self):
        ext, intr = self.extrinsics, self.intrinsics
        if ext.ndim == 2:
            ext = ext[None]
        if intr.ndim == 2:
            intr = intr[None]
        if ext.ndim != 3 or ext.shape[1:] != (4, 4):
            raise ValueError(f"extrinsics must be (B, 4, 4), got {tuple(self.extrinsics.shape)}")
        if intr.ndim != 3 or intr.shape[1:] != (3, 3):
            raise ValueError(f"intrinsics must be (B, 3, 3), got {tuple(self.intrinsics.shape)}")
        if ext.shape[0] != intr.shape[0]:
            if intr.shape[0] == 1:
                intr = intr.expand(ext.shape[0], 3, 3)
            elif ext.shape[0] == 1:
                ext = ext.expand(intr.shape[0], 4, 4)
            else:
                raise ValueError(f"batch sizes differ: extrinsics {ext.shape[0]}, intrinsics {intr.shape[0]}")
        n = ext.shape[0]
        intr = intr.to(device=ext.device, dtype=ext.dtype)
        near = _as_batch(self.near, n, device=ext.device, dtype=ext.dtype, name="near")
        far = _as_batch(self.far, n, device=ext.device, dtype=ext.dtype, name="far")
        if torch.any(near <= 0):
            raise ValueError(f"near must be > 0 (camera z of the near plane), got {near.tolist()}")
        if torch.any(far <= near):
            raise ValueError("far must be greater than near")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}×{self.height}")
        object.__setattr__(self, "extrinsics", ext)
        object.__setattr__(self, "intrinsics", intr)
        object.__setattr__(self, "near", near)
        object.__setattr__(self, "far", far)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # --- constructors -------------------------------------------------------------------------------
    @classmethod
    def from_look_at(
        cls,
        eye: Tensor,
        target: Tensor | None = None,
        up: Tensor | None = None,
        *,
        fov: Tensor | float,
        width: int = 512,
        height: int | None = None,
        near: Tensor | float = 0.1,
        far: Tensor | float = 100.0,
    ) -> "Camera":
        """Cameras at ``eye`` (B, 3) looking at ``target`` (default origin), horizontal ``fov`` in radians."""
        height = width if height is None else height
        ext = look_at_extrinsics(torch.as_tensor(eye, dtype=torch.float32) if not torch.is_tensor(eye) else eye, target, up)
        fov_t = torch.as_tensor(fov, device=ext.device, dtype=ext.dtype)
        if fov_t.ndim == 0:
            fov_t = fov_t.expand(ext.shape[0])
        intr = intrinsics_from_fov(fov_t, width, height, device=ext.device, dtype=ext.dtype)
        return cls(ext, intr, near, far, width, height)

    @staticmethod
    def cat(cameras: Sequence["Camera"]) -> "Camera":
        if not cameras:
            raise ValueError("Camera.cat needs at least one camera")
        w, h = cameras[0].width, cameras[0].height
        if any(c.width != w or c.height != h for c in cameras):
            raise ValueError("Camera.cat: all cameras must share one image size (use .resized first)")
        return Camera(
            torch.cat([c.extrinsics for c in cameras]),
            torch.cat([c.intrinsics for c in cameras]),
            torch.cat([c.near for c in cameras]),
            torch.cat([c.far for c in cameras]),
            w,
            h,
        )

    # --- batch behaviour ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.extrinsics.shape[0]

    def __getitem__(self, index) -> "Camera":
        if isinstance(index, int):
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        return Camera(self.extrinsics[index], self.intrinsics[index], self.near[index], self.far[index], self.width, self.height)

    def to(self, device=None, dtype=None) -> "Camera":
        f = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
        return Camera(f(self.extrinsics), f(self.intrinsics), f(self.near), f(self.far), self.width, self.height)

    @property
    def device(self) -> torch.device:
        return self.extrinsics.device

    @property
    def dtype(self) -> torch.dtype:
        return self.extrinsics.dtype

    # --- derived quantities -------------------------------------------------------------------------
    @property
    def rotation(self) -> Tensor:
        """(B, 3, 3) world→camera rotation; its rows are the camera axes in world coordinates."""
        return self.extrinsics[:, :3, :3]

    @property
    def translation(self) -> Tensor:
        return self.extrinsics[:, :3, 3]

    @property
    def position(self) -> Tensor:
        """(B, 3) camera centres in world coordinates."""
        return -(self.rotation.transpose(1, 2) @ self.translation[:, :, None])[:, :, 0]

    @property
    def fov_x(self) -> Tensor:
        return 2.0 * torch.atan(self.width / (2.0 * self.intrinsics[:, 0, 0]))

    @property
    def fov_y(self) -> Tensor:
        return 2.0 * torch.atan(self.height / (2.0 * self.intrinsics[:, 1, 1]))

    def resized(self, width: int, height: int | None = None) -> "Camera":
        """Same cameras for another image size (intrinsics scaled; the FoV is unchanged)."""
        height = width if height is None else height
        sx, sy = width / self.width, height / self.height
        k = self.intrinsics.clone()
        k[:, 0, :] *= sx
        k[:, 1, :] *= sy
        return Camera(self.extrinsics, k, self.near, self.far, width, height)

    def world_to_camera(self, points: Tensor) -> Tensor:
        """Points (V, 3) or (B, V, 3) in world space → (B, V, 3) in camera space."""
        if points.ndim == 2:
            points = points[None]
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (V, 3) or (B, V, 3), got {tuple(points.shape)}")
        if points.shape[0] not in (1, len(self)):
            raise ValueError(f"points batch {points.shape[0]} does not match {len(self)} cameras")
        rot = self.rotation.to(points.dtype)
        return points @ rot.transpose(1, 2) + self.translation.to(points.dtype)[:, None, :]

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """World points → (pixel coordinates (B, V, 2), camera depth (B, V))."""
        pc = self.world_to_camera(points)
        k = self.intrinsics.to(pc.dtype)
        z = pc[..., 2]
        u = k[:, None, 0, 0] * pc[..., 0] / z + k[:, None, 0, 2]
        v = k[:, None, 1, 1] * pc[..., 1] / z + k[:, None, 1, 2]
        return torch.stack([u, v], dim=-1), z

    def pixel_directions(self) -> Tensor:
        """(B, H, W, 3) camera-space directions ``((u-cx)/fx, (v-cy)/fy, 1)`` through the pixel centres."""
        k = self.intrinsics
        j = torch.arange(self.width, device=self.device, dtype=self.dtype) + 0.5
        i = torch.arange(self.height, device=self.device, dtype=self.dtype) + 0.5
        x = (j[None, :] - k[:, 0, 2, None]) / k[:, 0, 0, None]  # (B, W)
        y = (i[None, :] - k[:, 1, 2, None]) / k[:, 1, 1, None]  # (B, H)
        b = len(self)
        d = torch.empty(b, self.height, self.width, 3, device=self.device, dtype=self.dtype)
        d[..., 0] = x[:, None, :]
        d[..., 1] = y[:, :, None]
        d[..., 2] = 1.0
        return d

    def unproject(self, depth: Tensor) -> Tensor:
        """World points (B, H, W, 3) of a depth map (B, H, W) or (B, 1, H, W) of camera z (pixel centres).

        Background pixels (depth 0) map to the camera centre; mask them out with ``depth > 0``.
        """
        if depth.ndim == 4 and depth.shape[1] == 1:
            depth = depth[:, 0]
        if depth.shape != (len(self), self.height, self.width):
            raise ValueError(f"depth must be ({len(self)}, {self.height}, {self.width}), got {tuple(depth.shape)}")
        o, d = self.to(dtype=depth.dtype).pixel_rays(normalize=False)
        return o + depth[..., None] * d

    def pixel_rays(self, normalize: bool = True) -> tuple[Tensor, Tensor]:
        """World-space rays through the pixel centres: origins (B, H, W, 3), directions (B, H, W, 3).

        With ``normalize=False`` a direction has unit camera-z component, so the ray parameter equals depth.
        """
        d = self.pixel_directions() @ self.rotation[:, None]  # row-vector form of R^T d
        if normalize:
            d = d / d.norm(dim=-1, keepdim=True)
        o = self.position[:, None, None, :].expand_as(d)
        return o, d


# --- samplers ---------------------------------------------------------------------------------------


def _uniform(n: int, lo: float, hi: float, generator: torch.Generator | None, dtype=torch.float64) -> Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=generator, dtype=dtype)


def _uniform_directions(n: int, generator: torch.Generator | None) -> Tensor:
    d = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    norm = d.norm(dim=-1, keepdim=True)
    # a zero vector has probability zero; replace it rather than divide by zero
    d = torch.where(norm > 1e-12, d / norm.clamp_min(1e-12), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    return d


def sample_training_cameras(
    n: int,
    generator: torch.Generator | None = None,
    *,
    resolution: int = 512,
    r_min: float = 2.0,
    r_max: float = 100.0,
    device=None,
    dtype: torch.dtype = torch.float32,
) -> Camera:
    """The official SC-VAE training cameras.

    ``1/r² ~ U(1/r_max², 1/r_min²)``, ``fov = 2·asin(0.5/r)`` (the unit cube's inscribed sphere fills the
    view), direction uniform on the sphere looking at the origin with up +z, ``near ~ U(r−1, r)`` so the
    near plane slices through the object and exposes its interior, ``far = near + 2``.
    """
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    if not (1.0 < r_min < r_max):
        raise ValueError(f"need 1 < r_min < r_max (near = U(r-1, r) must stay positive), got {r_min}, {r_max}")
    inv_r2 = _uniform(n, 1.0 / r_max**2, 1.0 / r_min**2, generator)
    r = inv_r2.rsqrt()
    fov = 2.0 * torch.asin(0.5 / r)
    eye = _uniform_directions(n, generator) * r[:, None]
    near = r - torch.rand(n, generator=generator, dtype=torch.float64)  # U(r-1, r)
    far = near + 2.0
    cam = Camera.from_look_at(eye, fov=fov, width=resolution, near=near, far=far)
    return cam.to(device=device, dtype=dtype)


EVAL_RADIUS = 10.0  # distance of the fixed evaluation views from the origin


def eval_cameras(
    resolution: int = 512,
    *,
    radius: float = EVAL_RADIUS,
    pitch_deg: float = 30.0,
    fov_deg: float = 6.0,
    yaws_deg: Sequence[float] = EVAL_YAWS_DEG,
    near: float = 1.0,
    far: float = 100.0,
    device=None,
    dtype: torch.dtype = torch.float32,
) -> Camera:
    """The fixed evaluation views: radius 10, pitch 30°, FoV 6°, yaws 30°, 120°, 210°, 300°.

    Yaw/pitch follow the official convention: ``eye = r·(sin(yaw)·cos(pitch), cos(yaw)·cos(pitch), sin(pitch))``,
    looking at the origin with up +z.
    """
    eye = radius * _eval_directions(yaws_deg, pitch_deg)
    cam = Camera.from_look_at(eye, fov=math.radians(fov_deg), width=resolution, near=near, far=far)
    return cam.to(device=device, dtype=dtype)


def _eval_directions(yaws_deg: Sequence[float], pitch_deg: float) -> Tensor:
    """Unit (B, 3) float64 directions from the target to the evaluation cameras (the official convention)."""
    yaw = torch.tensor([math.radians(y) for y in yaws_deg], dtype=torch.float64)
    pitch = torch.full_like(yaw, math.radians(pitch_deg))
    return torch.stack([torch.sin(yaw) * torch.cos(pitch), torch.cos(yaw) * torch.cos(pitch), torch.sin(pitch)], dim=-1)


def framed_eval_cameras(
    points: Tensor,
    resolution: int = 512,
    *,
    margin: float = 1.1,
    pitch_deg: float = 30.0,
    fov_deg: float = 6.0,
    yaws_deg: Sequence[float] = EVAL_YAWS_DEG,
    device=None,
    dtype: torch.dtype = torch.float32,
) -> Camera:
    """The evaluation views (the yaws, pitch and FoV of :func:`eval_cameras`) framed on ``points`` (N, 3):
    each looks at the centre of their bounding box from the distance at which their bounding sphere about
    that centre, ``margin`` times larger, just fits the field of view. The whole object is then inside every
    view, whatever its size and position (the fixed views cut the corners of a unit-cube object)."""
    p = torch.as_tensor(points).detach().reshape(-1, 3).to(device="cpu", dtype=torch.float64)
    if p.shape[0] == 0:
        raise ValueError("framed_eval_cameras: no points to frame")
    centre = (p.min(dim=0).values + p.max(dim=0).values) / 2.0
    reach = max(float((p - centre).norm(dim=-1).max()), 1e-6) * float(margin)
    distance = reach / math.sin(math.radians(fov_deg) / 2.0)
    eye = centre + distance * _eval_directions(yaws_deg, pitch_deg)
    cam = Camera.from_look_at(eye, centre, fov=math.radians(fov_deg), width=resolution, near=distance - reach,
                              far=distance + reach)
    return cam.to(device=device, dtype=dtype)


def _radical_inverse_base2(i: Tensor) -> Tensor:
    """Van der Corput radical inverse in base 2 of non-negative int64 indices (< 2^32)."""
    x = i.to(torch.int64) & 0xFFFFFFFF
    x = ((x & 0x55555555) << 1) | ((x & 0xAAAAAAAA) >> 1)
    x = ((x & 0x33333333) << 2) | ((x & 0xCCCCCCCC) >> 2)
    x = ((x & 0x0F0F0F0F) << 4) | ((x & 0xF0F0F0F0) >> 4)
    x = ((x & 0x00FF00FF) << 8) | ((x & 0xFF00FF00) >> 8)
    x = ((x & 0x0000FFFF) << 16) | ((x & 0xFFFF0000) >> 16)
    return x.to(torch.float64) / 2.0**32


def sphere_directions(n: int, method: str = "hammersley", *, azimuth_offset: float = 0.0) -> Tensor:
    """``n`` unit directions (n, 3), evenly spread over the sphere (equal-area in z, low-discrepancy in azimuth).

    ``method``: ``"hammersley"`` (azimuth = radical inverse of i) or ``"fibonacci"`` (golden-angle azimuth).
    ``azimuth_offset`` (in turns) rotates the whole set about z.
    """
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    i = torch.arange(n, dtype=torch.float64)
    z = 1.0 - 2.0 * (i + 0.5) / n
    if method == "hammersley":
        turns = _radical_inverse_base2(torch.arange(n))
    elif method == "fibonacci":
        turns = i * (2.0 / (1.0 + math.sqrt(5.0)))  # golden ratio conjugate, in turns
    else:
        raise ValueError(f"unknown sphere method {method!r}; use 'hammersley' or 'fibonacci'")
    phi = 2.0 * math.pi * (turns + azimuth_offset)
    s = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    return torch.stack([s * torch.cos(phi), s * torch.sin(phi), z], dim=-1)


def sphere_cameras(
    n: int,
    generator: torch.Generator | None = None,
    *,
    method: str = "hammersley",
    fov_deg: float | tuple[float, float] = (10.0, 70.0),
    fov_distribution: str = "inverse_square_radius",
    resolution: int = 512,
    random_rotation: bool | None = None,
    device=None,
    dtype: torch.dtype = torch.float32,
) -> Camera:
    """``n`` cameras on a sphere-covering direction set, looking at the origin (prompt / outer-surface views).

    ``radius = (√3/2) / sin(fov/2)`` so the bounding sphere of the unit cube exactly fills the view.
    ``fov_deg`` is a fixed FoV or a ``(min, max)`` range sampled per camera:

    * ``fov_distribution="inverse_square_radius"`` (official data toolkit): ``1/r²`` uniform between the
      radii of the two FoV bounds, fov derived from r;
    * ``fov_distribution="uniform"``: fov ~ U(min, max).

    ``random_rotation`` (default: on when a generator is given) rotates the direction set about z by a random
    azimuth, as the official renders offset their Hammersley sequence.
    near = r − 1 (at least 0.05·r), far = r + 1 (the object lies within radius √3/2 of the origin).
    """
    dirs = sphere_directions(n, method, azimuth_offset=0.0)
    if random_rotation is None:
        random_rotation = generator is not None
    if random_rotation:
        offset = float(torch.rand((), generator=generator, dtype=torch.float64))
        dirs = sphere_directions(n, method, azimuth_offset=offset)
    half = math.sqrt(3.0) / 2.0
    if isinstance(fov_deg, (tuple, list)):
        lo, hi = (math.radians(float(x)) for x in fov_deg)
        if not (0.0 < lo <= hi < math.pi):
            raise ValueError(f"fov range must satisfy 0 < min <= max < 180°, got {fov_deg}")
        if fov_distribution == "inverse_square_radius":
            r_lo, r_hi = half / math.sin(hi / 2.0), half / math.sin(lo / 2.0)
            r = _uniform(n, 1.0 / r_hi**2, 1.0 / r_lo**2, generator).rsqrt()
            fov = 2.0 * torch.asin(half / r)
        elif fov_distribution == "uniform":
            fov = _uniform(n, lo, hi, generator)
            r = half / torch.sin(fov / 2.0)
        else:
            raise ValueError(f"unknown fov_distribution {fov_distribution!r}; use 'inverse_square_radius' or 'uniform'")
    else:
        fov = torch.full((n,), math.radians(float(fov_deg)), dtype=torch.float64)
        r = half / torch.sin(fov / 2.0)
    near = torch.maximum(r - 1.0, 0.05 * r)  # stays positive for very wide fixed FoVs
    cam = Camera.from_look_at(dirs * r[:, None], fov=fov, width=resolution, near=near, far=r + 1.0)
    return cam.to(device=device, dtype=dtype)
