"""``motion_exposure`` camera model: the paper's blur and exposure model with the camera's motion
during the exposure in place of one image shift.

The sensor image keeps the paper's form (``blur_exposure``),

    Ĉ = ω_trans · mean_k C̄(u + s_k f(u)) + ω_raw · C̄,   s_k = k / (N - 1), k = 1 .. N - 1,

where f is the image motion of a small camera motion ξ = (rotation r, translation t) over the
exposure, from the render's own depth: the pixel u with ray d(u) = K⁻¹ (u, 1) and inverse depth
ρ(u) moves to u + f(u) = π(R(r) d(u) + ρ(u) t) (sampled bilinearly, border pixels repeated; pixel
centres at integer coordinates). Where the render holds no surface ρ = 0: only the rotation moves
it. The samples between lie along the straight line to u + f(u), which is the motion's path to
first order (a blur's motion is a few degrees and centimetres). The frame's pose is taken as the
exposure's end, as the synthetic sensor makes its blur (the average of renders up to the frame's
pose): the image of a sensor whose pose stamps the exposure's middle is blurred both ways about
it, which this one-sided form does not express exactly.

Why: a motion blur is the average of the images along the camera's path during the exposure.
A rotation moves every pixel about alike, which the paper's one shift T(x, y) expresses; a
translation moves near surfaces further than far ones, which no single shift can. On the
sensor-effects room, where the camera orbits the room looking across it, the best single shift
leaves 2.8 px of a frame's ~10 px blur unexplained (benchmarks/RESULTS.md, "Camera model: the
room's blur is not one shift"). The render's depth stands for the depth of what each pixel saw
during the exposure (the warp is backward: for the whole motion exact for the rotation, to
first order in the motion for the translation away from depth edges), and is taken as it is: the
camera model fits the motion, not the geometry.

Per frame: [ω_raw, ω_trans] from the paper's [0.5, 0.5], and the motion, in one of two forms
(``motion``): ``trajectory`` (the default), one fraction s from 0 of the camera's motion from
the previous mapped frame's pose to this frame's, (r, t) = s · (log R_rel, t_rel) with
T_rel = T_frame⁻¹ T_previous (first order in the motion, as the samples' straight path); or
``free``, r (radians, axis-angle) and t (metres, camera axes) from 0. The poses are known (the
map's input), and an exposure's motion is a fraction of the way between frames, its shutter time
over the frame interval, for a camera that moves smoothly: one value a frame where ``free`` fits
six, and a sharp frame's is one value to keep at 0. The previous frame is the previous *mapped*
one: with ``dataset.stride`` > 1, or after a frame withheld from mapping, the path spans several
frame intervals and the same shutter fits a proportionally smaller s. The first mapped frame, with no previous
pose, gets no motion in that form (its gains still fit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from omnimap_core.interfaces import PluginSpec, hookimpl

from .blur_exposure import INITIAL_WEIGHTS, BlurExposureCamera

#: every this many pixels along each axis, the image motion behind ``state``'s ``motion_px``
MOTION_PROBE_STRIDE = 8
#: the forms of a frame's motion during its exposure (module docstring)
MOTIONS = ("free", "trajectory")


@dataclass
class MotionExposureCameraConfig:
    #: Adam learning rate of ω_raw and ω_trans (the official OmniMap implementation's, as ``blur_exposure``)
    lr_weights: float = 0.01
    #: Adam learning rate of the rotation r, radians: three times the official shift rate (1e-3
    #: half-image widths a step, ``blur_exposure``) as an angle at a 63° horizontal field of view
    #: (1e-3 · tan 31.5° = 6.1e-4 rad), chosen on the sensor-effects room's selection seed
    #: (benchmarks/RESULTS.md, "Camera model: the exposure's camera motion")
    lr_rotation: float = 1.8e-3
    #: Adam learning rate of the translation t, metres: the same image motion a step as
    #: ``lr_rotation`` for a surface 2 m away
    lr_translation: float = 3.6e-3
    #: samples of the exposure's motion (the raw render and N - 1 warped copies): the
    #: discretised integral of the paper's Eq. (blur); 2 is the paper's one copy. 4 scored as 8
    #: on the selection seed and the three reported seeds of the sensor-effects room and on the
    #: clean room, at less cost (benchmarks/RESULTS.md, "Camera model: fewer motion samples")
    motion_samples: int = 4
    #: the motion's form: "trajectory" (a fraction per frame of the camera's motion since the
    #: previous mapped frame) or "free" (r, t per frame; module docstring); "trajectory" scored
    #: higher on all four seeds of the sensor-effects room (benchmarks/RESULTS.md, "Camera model:
    #: the exposure's motion along the trajectory")
    motion: str = "trajectory"
    #: Adam learning rate of the fraction s ("trajectory"): chosen on the sensor-effects room's
    #: selection seed over 0.02 (s = 1 within 50 steps, the lower end of the camera steps a keyframe
    #: gets) and 0.06 (benchmarks/RESULTS.md, "Camera model: the exposure's motion along the trajectory")
    lr_fraction: float = 0.06


def _skew(vectors: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrices."""
    x, y, z = vectors.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*vectors.shape[:-1], 3, 3)


def image_motion(rays: torch.Tensor, inverse_depth: torch.Tensor, K: torch.Tensor, rotation: torch.Tensor,
                 translation: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates [H, W, 2] (x, y) where the camera motion (``rotation`` [3] axis-angle,
    ``translation`` [3]) takes the point seen along ``rays`` [H, W, 3] (z = 1) at
    ``inverse_depth`` [H, W] (0: at infinity)."""
    R = torch.linalg.matrix_exp(_skew(rotation))
    points = rays @ (K @ R).T + inverse_depth[..., None] * (K @ translation)
    return points[..., :2] / points[..., 2:].clamp_min(1e-6)


class MotionExposureCamera(BlurExposureCamera):
    """Per-frame [ω_raw, ω_trans] and the motion's parameters (rotation r [3] and translation t [3],
    or the fraction s [1] of the motion since the previous frame), created the first time a frame
    index is seen; on the CPU like ``blur_exposure``'s, moved to the image's device in
    :meth:`apply_view`. Needs the view's geometry: :meth:`apply` alone raises."""

    def __init__(self, config: MotionExposureCameraConfig):
        if config.motion not in MOTIONS:
            raise ValueError(f"camera.motion: one of {', '.join(MOTIONS)}, got {config.motion!r}")
        super().__init__(config)
        #: frame index -> (weights, rotation, translation) or (weights, fraction), leaf tensors
        self._frames: dict[int, tuple[torch.Tensor, ...]] = {}
        #: "trajectory": frame index -> (log R_rel, t_rel) [6] of the motion since the previous frame
        self._paths: dict[int, torch.Tensor] = {}
        #: "trajectory": the last observed frame's pose, float64 [4, 4]
        self._last_pose: np.ndarray | None = None
        #: frame index -> median image motion over the whole exposure (pixels) at the last application
        self._motion_px: dict[int, float] = {}
        #: (view size, device, dtype, K) -> each pixel's ray K⁻¹ (u, v, 1) and its coordinates (u, v)
        self._grids: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _parameters(self, frame_index: int) -> tuple[torch.Tensor, ...]:
        frame_index = int(frame_index)
        if frame_index not in self._frames:
            weights = torch.tensor(INITIAL_WEIGHTS, dtype=torch.float32, requires_grad=True)
            motion = (torch.zeros(3, requires_grad=True), torch.zeros(3, requires_grad=True)) if self.config.motion == "free" \
                else (torch.zeros(1, requires_grad=True),)
            self._frames[frame_index] = (weights, *motion)
        return self._frames[frame_index]

    def _motion(self, frame_index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The frame's exposure motion (rotation [3], translation [3]), differentiable."""
        weights, *motion = self._parameters(frame_index)
        if self.config.motion == "free":
            return motion[0], motion[1]
        path = self._paths.get(int(frame_index), torch.zeros(6)) * motion[0]
        return path[:3], path[3:]

    def observe_pose(self, frame_index: int, T_world_cam: np.ndarray) -> None:
        """"trajectory": record the motion from the previous observed frame's pose to this one's."""
        if self.config.motion != "trajectory":
            return
        pose = np.asarray(T_world_cam, dtype=np.float64)
        if self._last_pose is not None:
            relative = np.linalg.solve(pose, self._last_pose)  # T_frame⁻¹ T_previous
            rotation = Rotation.from_matrix(relative[:3, :3]).as_rotvec()
            self._paths[int(frame_index)] = torch.tensor(np.r_[rotation, relative[:3, 3]], dtype=torch.float32)
        self._last_pose = pose

    def apply(self, image: torch.Tensor, frame_index: int) -> torch.Tensor:
        raise TypeError("camera 'motion_exposure' warps the render by the camera's motion, which needs the view's depth "
                        "and intrinsics: call apply_view(image, frame_index, depth, K)")

    def _view_grid(self, K: torch.Tensor, height: int, width: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        key = (height, width, like.device, like.dtype, *K.flatten().tolist())
        if key not in self._grids:
            v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
            pixels = torch.stack([u, v, torch.ones_like(u)], -1)
            rays = pixels @ torch.linalg.inv(K.double().cpu()).T
            self._grids = {key: (rays.to(like), pixels[..., :2].to(like))}  # one view size at a time
        return self._grids[key]

    def apply_view(self, image: torch.Tensor, frame_index: int, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        weights = self._parameters(frame_index)[0].to(image)
        rotation, translation = (p.to(image) for p in self._motion(frame_index))
        height, width = image.shape[:2]
        self._image_sizes[int(frame_index)] = (width, height)
        K = K.to(image)
        rays, start = self._view_grid(K, height, width, image)
        inverse_depth = torch.where(depth > 0, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth)).to(image)
        end = image_motion(rays, inverse_depth, K, rotation, translation)
        copies = self.config.motion_samples - 1
        fractions = torch.arange(1, copies + 1, dtype=image.dtype, device=image.device)[:, None, None, None] / copies
        pixels = start + fractions * (end - start)
        scale = torch.tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)], dtype=image.dtype, device=image.device)
        grid = (pixels * scale - 1.0).reshape(1, copies * height, width, 2)  # the copies stacked along the height
        moved = F.grid_sample(image.permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
        moved = moved.reshape(3, copies, height, width).mean(dim=1).permute(1, 2, 0)
        with torch.no_grad():
            probe = (end - start)[::MOTION_PROBE_STRIDE, ::MOTION_PROBE_STRIDE]
            self._motion_px[int(frame_index)] = float(probe.norm(dim=-1).median())
        return weights[1] * moved + weights[0] * image

    def param_groups(self, frame_index: int) -> list[dict]:
        weights, *motion = self._parameters(frame_index)
        if self.config.motion == "trajectory":
            return [{"params": [weights], "lr": self.config.lr_weights}, {"params": motion, "lr": self.config.lr_fraction}]
        return [{"params": [weights], "lr": self.config.lr_weights},
                {"params": [motion[0]], "lr": self.config.lr_rotation},
                {"params": [motion[1]], "lr": self.config.lr_translation}]

    def state(self) -> dict[str, list[float]]:
        """[ω_raw, ω_trans, r (3, radians), t (3, metres), motion_px] for every frame the model was
        applied to: motion_px is the median image motion over the whole exposure, in pixels, at
        the frame's last application (on a grid of every MOTION_PROBE_STRIDE-th pixel)."""
        return {str(index): [float(x) for x in torch.cat([self._frames[index][0], *self._motion(index)]).detach()]
                + [self._motion_px.get(index, 0.0)] for index in sorted(self._frames) if index in self._image_sizes}

    def image_motion_px(self) -> dict[int, float]:
        """Frame index -> the median image motion (pixels) over its exposure, for the frames applied."""
        return {index: self._motion_px.get(index, 0.0) for index in self._image_sizes}

    def state_dict(self) -> dict[str, np.ndarray]:
        indices = sorted(self._frames)
        def stack(part: int, size: int) -> np.ndarray:
            return torch.stack([self._frames[i][part].detach() for i in indices]).numpy() if indices else np.zeros((0, size), np.float32)

        applied = [i for i in indices if i in self._image_sizes]
        state = {"frames": np.array(indices, np.int64), "weights": stack(0, 2),
                 "applied_frames": np.array(applied, np.int64),
                 "applied_sizes": np.array([self._image_sizes[i] for i in applied], np.int64).reshape(-1, 2),
                 "applied_motion_px": np.array([self._motion_px.get(i, 0.0) for i in applied], np.float64)}
        if self.config.motion == "free":
            return {**state, "rotation": stack(1, 3), "translation": stack(2, 3)}
        paths = sorted(self._paths)
        return {**state, "fraction": stack(1, 1), "path_frames": np.array(paths, np.int64),
                "paths": torch.stack([self._paths[i] for i in paths]).numpy() if paths else np.zeros((0, 6), np.float32),
                "last_pose": np.zeros((0, 4, 4)) if self._last_pose is None else self._last_pose[None]}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        motion = [state["rotation"], state["translation"]] if self.config.motion == "free" else [state["fraction"]]
        self._frames = {int(i): tuple(torch.tensor(v, requires_grad=True) for v in values)
                        for i, *values in zip(state["frames"], state["weights"], *motion)}
        self._image_sizes = {int(i): (int(w), int(h)) for i, (w, h) in zip(state["applied_frames"], state["applied_sizes"])}
        self._motion_px = {int(i): float(m) for i, m in zip(state["applied_frames"], state["applied_motion_px"])}
        if self.config.motion == "trajectory":
            self._paths = {int(i): torch.tensor(p) for i, p in zip(state["path_frames"], state["paths"])}
            self._last_pose = np.array(state["last_pose"][0], np.float64) if len(state["last_pose"]) else None


@hookimpl
def omnimap_camera_models():
    return [PluginSpec("motion_exposure", MotionExposureCamera, MotionExposureCameraConfig,
                       "per-frame blur (the render warped by the camera's motion, with its depth) and exposure (weights)")]
