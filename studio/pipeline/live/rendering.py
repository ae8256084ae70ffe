"""Drawing the participant image: through the one compositor (:mod:`studio.render.compositor`).

Each way the face can be shown (:class:`Identity`: the own face, or a target by copy or map)
has one :class:`~studio.render.compositor.Compositor` per render mode it uses, all at the
source's frame size and on the session's one GL context. ``"model"`` (the default) draws
the output model's face on the plain background (``canvas=None``: no camera pixel is an
input; drawn in a box round the face, :class:`BoxedCompositor`); ``"video"`` (own face
only) warps the camera frame's face to the manipulated shape and adds the model's change of
appearance. :class:`FaceRenderer` holds the faces and draws each frame.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from studio.core.manipulate import (
    Manipulation,
    ManipulationState,
    Transfer,
    manipulate_frame,
    prepare,
)
from studio.core.model import AAM
from studio.core.render_cpu import plain_image
from studio.pipeline.live.settings import VIDEO_REFUSED, LiveValues, SettingsFrame


def compose_options(mode: str, feather_px: float, background) -> Any:
    """The compositor's options for a live render mode (``"model"`` or ``"video"``)."""
    from studio.render.compositor import ComposeOptions

    if mode == "video":
        return ComposeOptions(mode="video", feather_px=feather_px)
    return ComposeOptions(
        mode="model", feather_px=feather_px, background=tuple(int(c) for c in background)
    )


@dataclass
class Identity:
    """One way of rendering the face: the own face, or a target by copy or map, with its
    compositors by render mode (made at the warm-up, at the source's frame size)."""

    key: tuple[str | None, str | None]
    state: ManipulationState
    compositors: dict[str, Any] = field(default_factory=dict)

    def release(self) -> None:
        for c in self.compositors.values():
            c.close()
        self.compositors = {}


class BoxedCompositor:
    """Model mode drawn in a box round the face only, pasted onto the plain background.

    The model-only face on a plain background is background outside the face, so it is
    drawn by a :class:`~studio.render.compositor.Compositor` the size of a box round the
    face (its bounding box plus the feather and a margin, with ``headroom`` to spare for
    the face growing and moving) instead of the whole frame, and pasted into a copy of
    the background frame: the same pixels (the mesh is only translated by whole pixels),
    a fraction of the work and of the read-back at 720p. When the face outgrows the box
    the box is made anew, larger (one slow frame, noted).

    Same ``compose`` call as the compositor's, with ``canvas=None`` (model mode only).
    """

    def __init__(
        self,
        model: AAM,
        size: tuple[int, int],
        renderer: str,
        options: Any,
        ctx: Any = None,
        headroom: float = 1.6,
    ):
        if options.mode != "model" or options.background is None:
            raise ValueError("the boxed compositor draws the model-only face on a colour")
        self.model = model
        self.size = (int(size[0]), int(size[1]))
        self.renderer = renderer
        self.options = options
        self.ctx = ctx
        self.headroom = float(headroom)
        self.margin = int(np.ceil(2 * options.feather_px)) + 4
        w, h = self.size
        self.background = np.empty((h, w, 3), np.uint8)
        self.background[:] = np.asarray(options.background, np.uint8)
        self.notes: list[str] = []
        self._inner: Any = None
        self.box: tuple[int, int] = (0, 0)
        self.name = renderer
        self.remade = 0

    def _fit_box(self, lo: np.ndarray, hi: np.ndarray) -> None:
        from studio.render.compositor import Compositor

        need = hi - lo + 2 * self.margin
        if self._inner is not None and need[0] <= self.box[0] and need[1] <= self.box[1]:
            return
        w, h = self.size
        bw = min(w, int(np.ceil(need[0] * self.headroom / 16.0)) * 16)
        bh = min(h, int(np.ceil(need[1] * self.headroom / 16.0)) * 16)
        if self._inner is not None:
            self._inner.close()
            self.remade += 1
            self.notes.append(
                f"the face outgrew its render box; made anew at {bw}x{bh} (one slow frame)"
            )
        self._inner = Compositor(self.model, (bw, bh), self.renderer, self.options, ctx=self.ctx)
        self.notes += [n for n in self._inner.notes if n not in self.notes]
        self.name = self._inner.name
        self.box = (bw, bh)

    def compose(
        self,
        canvas: np.ndarray | None,
        canvas_points: np.ndarray | None,
        out_points: np.ndarray,
        out_appearance: np.ndarray,
        canvas_appearance: np.ndarray | None = None,
        canvas_values: np.ndarray | None = None,
    ) -> np.ndarray:
        if canvas is not None:
            raise ValueError("the boxed compositor draws onto the plain background only")
        dst = np.asarray(out_points, dtype=np.float64)
        if not np.all(np.isfinite(dst)):
            raise ValueError("out_points contains NaN or inf")
        lo, hi = dst.min(0), dst.max(0)
        self._fit_box(lo, hi)
        w, h = self.size
        bw, bh = self.box
        # the box centred on the face, inside the frame, at whole pixels
        x0 = int(np.clip(np.floor((lo[0] + hi[0] - bw) / 2), 0, w - bw))
        y0 = int(np.clip(np.floor((lo[1] + hi[1] - bh) / 2), 0, h - bh))
        face = self._inner.compose(None, None, dst - np.array([x0, y0], np.float64), out_appearance)
        out = self.background.copy()
        out[y0 : y0 + bh, x0 : x0 + bw] = face
        return out

    def info(self) -> str:
        return "" if self._inner is None else self._inner.info()

    def close(self) -> None:
        if self._inner is not None:
            self._inner.close()
            self._inner = None


def video_allowed(sf: SettingsFrame) -> bool:
    """The video-pixel render only for the own face, with no cross-fade to or from a
    target in progress."""
    return sf.values.target is None and sf.fade_from is None


Key = tuple[str | None, str | None]


class FaceRenderer:
    """What the participant sees, drawn: the ways the face can be shown (:class:`Identity`:
    the own face, a target by copy or map, with their manipulation states), their
    compositors by render mode on one GL context, the render mode of each frame, the
    cross-fade between two faces and the neutral face.

    The states are made on any thread (:meth:`identity`; the GUI may ask for a new face
    while frames run); everything that draws runs on the session's thread (GL).

    Parameters
    ----------
    model : AAM, the tracked person's model
    targets : {name: AAM}, the models the face can be carried onto
    renderer : "gl" or "cpu" ("gl" falls back to the CPU, noted, without a context)
    background : (r, g, b), feather_px, limit_sd : as :class:`LiveSession`'s
    transfer : Transfer, optional, a precomputed map (else made for the first map face)
    init_points : (n_points, 2), optional, the face in the first frame (the default pose)
    note : callable, called with each thing the user should know (once each)
    """

    def __init__(
        self,
        model: AAM,
        targets: dict[str, AAM],
        *,
        renderer: str = "gl",
        background=(0, 0, 0),
        feather_px: float = 4.0,
        limit_sd: float = 3.0,
        transfer: Transfer | None = None,
        init_points: np.ndarray | None = None,
        note: Callable[[str], None] = lambda text: None,
    ):
        self.model = model
        self.targets = targets
        self.kind = renderer
        self.background = tuple(int(c) for c in background)
        self.feather_px = float(feather_px)
        self.limit_sd = float(limit_sd)
        self.transfer = transfer
        self.init_points = None if init_points is None else np.asarray(init_points, np.float64)
        self.note = note
        self.identities: dict[Key, Identity] = {}
        self.reference_pose: np.ndarray | None = None
        self.size: tuple[int, int] | None = None
        self.ctx: Any = None
        self._lock = threading.Lock()

    # ---------------------------------------------------------------- faces (any thread)
    def check_target(self, target: str | None) -> None:
        if target is not None and target not in self.targets:
            have = ", ".join(self.targets) or "none"
            raise ValueError(f"no target model named {target!r} (target models: {have})")

    def identity(self, key: Key) -> Identity:
        """The face ``(target, transfer)`` (``(None, None)``: the own face), its
        manipulation state made the first time (the copy model, the map)."""
        ident = self.identities.get(key)
        if ident is not None:
            return ident
        with self._lock:
            ident = self.identities.get(key)
            if ident is None:
                target, mode = key
                if target is None:
                    state = prepare(self.model, Manipulation(limit_sd=self.limit_sd))
                else:
                    self.check_target(target)
                    m = Manipulation(
                        limit_sd=self.limit_sd, transfer_target=target, transfer_mode=mode
                    )
                    state = prepare(self.model, m, self.targets[target], transfer=self.transfer)
                    if mode == "map" and self.transfer is None:
                        self.transfer = state.transfer
                state.reference_pose = self.reference_pose
                ident = Identity(key, state)
                self.identities = {**self.identities, key: ident}  # readers see old or new
            return ident

    def set_reference_pose(self, pose: np.ndarray | None) -> None:
        """The pose the pose gain scales about (None: the next tracked pose)."""
        self.reference_pose = None if pose is None else np.asarray(pose, np.float64).copy()
        for ident in self.identities.values():
            ident.state.reference_pose = (
                None if self.reference_pose is None else self.reference_pose.copy()
            )

    # ---------------------------------------------------------------- drawing (GL thread)
    def resize(self, size: tuple[int, int]) -> None:
        """Draw frames of ``size`` (width, height) from now on (compositors made anew)."""
        size = (int(size[0]), int(size[1]))
        if self.size != size:
            self.release_compositors()
            self.size = size

    def compositor(self, ident: Identity, mode: str):
        comp = ident.compositors.get(mode)
        if comp is None:
            from studio.render.compositor import Compositor

            if self.kind == "gl" and self.ctx is None:
                from studio.render.gl import GLUnavailable, create_context

                try:
                    self.ctx = create_context()
                except GLUnavailable as e:
                    self.note(f"OpenGL unavailable ({e}); rendering on the CPU")
                    self.kind = "cpu"
            assert self.size is not None, "resize() first"
            # the model-only face in a box round the face (the same pixels, less work)
            make = BoxedCompositor if mode == "model" else Compositor
            comp = make(
                ident.state.output_model,
                self.size,
                self.kind,
                compose_options(mode, self.feather_px, self.background),
                ctx=self.ctx if self.kind == "gl" else None,
            )
            for n in comp.notes:
                self.note(n)
            ident.compositors[mode] = comp
        return comp

    @property
    def info(self) -> str:
        """``"gl: <GL_RENDERER>"`` or ``"cpu"``."""
        if self.kind == "gl" and self.ctx is not None:
            return "gl: " + str(self.ctx.info.get("GL_RENDERER", "unknown"))
        return self.kind

    def manipulate(self, ident: Identity, values: LiveValues, p, lam, q):
        m = Manipulation(
            shape_gain=values.shape_gain,
            appearance_gain=values.appearance_gain,
            pose_gain=values.pose_gain,
            limit_sd=self.limit_sd,
            transfer_target=ident.key[0],
            transfer_mode=ident.key[1] or "copy",
        )
        return manipulate_frame(self.model, p, lam, q, m, ident.state)

    def draw(
        self,
        key: Key,
        values: LiveValues,
        p,
        lam,
        q,
        mode: str = "model",
        frame: np.ndarray | None = None,
        points: np.ndarray | None = None,
        app: np.ndarray | None = None,
    ) -> np.ndarray:
        """One face's image for tracked parameters ``p``, ``lam``, ``q`` (sd, pose).
        ``mode="model"``: the face on the plain background (no camera pixel is an input);
        ``"video"`` (the own face only): ``frame``'s face, tracked at ``points`` with
        appearance ``app``, warped to the manipulated shape."""
        ident = self.identity(key)
        p2, lam2, q2 = self.manipulate(ident, values, p, lam, q)
        dst = ident.state.output_model.shape_instance(p2, q2)
        comp = self.compositor(ident, mode)
        if mode == "video":
            if key != (None, None):  # the structural guarantee, whatever the caller
                raise RuntimeError(VIDEO_REFUSED)
            return comp.compose(frame, points, dst, lam2, canvas_appearance=app)
        img = comp.compose(None, None, dst, lam2)
        for n in getattr(comp, "notes", ()):
            self.note(n)
        return img

    def render(
        self,
        sf: SettingsFrame,
        p,
        lam,
        q,
        frame: np.ndarray | None = None,
        points: np.ndarray | None = None,
    ) -> tuple[np.ndarray, str]:
        """The participant image for a frame with settings ``sf`` (read-only, sharing no
        memory with the camera frame) and how it was drawn ("model" or "video"; video
        only when asked for, for the own face, outside a cross-fade, with a frame)."""
        video = sf.values.render == "video" and video_allowed(sf) and frame is not None
        mode = "video" if video else "model"
        img = self.draw(sf.values.identity, sf.values, p, lam, q, mode, frame, points, lam)
        if sf.fade_from is not None and sf.fade < 1.0:
            other = self.draw(sf.fade_from, sf.values, p, lam, q)
            blend = other.astype(np.float32) * (1.0 - sf.fade) + img.astype(np.float32) * sf.fade
            img = np.clip(blend + 0.5, 0, 255).astype(np.uint8)
        if frame is not None and np.may_share_memory(img, frame):
            img = img.copy()
        img.flags.writeable = False
        return img, mode

    def neutral(self, sf: SettingsFrame, pose: np.ndarray | None) -> np.ndarray:
        """The mean face at ``pose`` (None: the initial or a centred pose), model-only;
        a plain background if even that fails (never the camera)."""
        if pose is None:
            pose = self.default_pose()
        zeros_p = np.zeros(self.model.n_shape_modes)
        zeros_a = np.zeros(self.model.n_appearance_modes)
        try:
            return self.render(sf, zeros_p, zeros_a, pose)[0]
        except Exception as e:  # noqa: BLE001 - even then: a blank canvas, not the camera
            self.note(f"neutral rendering failed ({type(e).__name__}: {e})")
            assert self.size is not None
            img = plain_image(self.size[1], self.size[0], self.background)
            img.flags.writeable = False
            return img

    def default_pose(self) -> np.ndarray:
        """The pose of the face in the first frame, or of a face centred in the frame
        (0.45 of its smaller side)."""
        if self.init_points is not None:
            return self.model.shape.project(self.init_points)[1]
        assert self.size is not None
        w, h = self.size
        mean = self.model.shape.mean
        c = mean - mean.mean(0)
        size = float((c.max(0) - c.min(0)).mean())
        pts = c * (0.45 * min(w, h) / max(size, 1e-6)) + np.array([(w - 1) / 2, (h - 1) / 2])
        return self.model.shape.project(pts)[1]

    def release_compositors(self) -> None:
        for ident in self.identities.values():
            ident.release()

    def release(self) -> None:
        """Free the compositors and the GL context (on the thread that drew)."""
        self.release_compositors()
        if self.ctx is not None:
            self.ctx.release()
            self.ctx = None
