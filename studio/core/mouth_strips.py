"""The inner mouth where a gain opens it wider than the frame's: rigid teeth and a gap.

Part of the video-pixel render (:mod:`studio.core.render_video`, whose module docstring
gives the whole algorithm): :class:`MouthStrips` cuts the inner-lip polygon of an 8-point
``mouth_inner`` group into an upper strip (the upper teeth, hanging from the upper lip and
held to the skull where the lip rises past the frame's, which uncovers more of their
crown), a lower strip (the tongue and the lower teeth, with the jaw) and the gap between
them (the frame's dark interior reflected, then the cavity colour, :func:`cavity_colour`).
It makes mesh vertices and weights only; both video passes draw them like the rest of the
face's mesh.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from studio.core.template import face_size

if TYPE_CHECKING:  # pragma: no cover
    from studio.core.template import Template

SPLIT_RANGE = (0.2, 0.8)
"""Where the mouth's strips may meet, as fractions of the way from upper to lower lip."""

SPLIT_SAMPLES = 33
SPLIT_SOFTNESS = 0.03
"""The soft minimum's temperature, in luminance (0..1), for :meth:`MouthStrips.split`."""

UPPER_TEETH_LEVEL = 0.6
"""Across the mouth (whiteness, the least of R, G, B, averaged along its width), a sample
is teeth from this far between the darkest and the whitest (:meth:`MouthStrips.split`)."""

UPPER_TEETH_CONTRAST = (0.2, 0.3)
"""Whiteness (0..1) between the darkest and the whitest across the mouth below the first of
which the mouth shows no teeth to keep up, from the second surely (smoothly between: a
hard 0.25 moved the split by 3 px between two frames whose teeth differed by 2 levels;
:meth:`MouthStrips.split`)."""

UPPER_GAP = (0.02, 0.04)
"""Teeth that start at most ``UPPER_GAP[0]`` of the face size below the upper inner lip
hang from it (the upper teeth, behind the thin shadow of the lip); from ``UPPER_GAP[1]``
on they are the lower teeth seen through an open mouth (speaker-e's frames 11 and 120:
the same teeth, 28 px below the upper lip in frame 11, moved 40 px down with the lower
lip, 37 px, and the chin, 34 px, while the nose moved 11 px); blended in between
(:meth:`MouthStrips.split`)."""

UPPER_CAVITY = (0.02, 0.03)
"""Teeth under the upper lip are kept up only when they end at least ``UPPER_CAVITY[1]``
of the face size above the lower inner lip (blended from ``UPPER_CAVITY[0]``): a run of
teeth from lip to lip is also what speaker-e's thin upper row touching the lower teeth
looks like (frames 33, 54, 102), where the darkest line is right (:meth:`MouthStrips.split`)."""

CAVITY_LEVEL = 0.2
"""The reflection stops where the canvas below the split gets this far from the darkest
so far to the whitest below the split (whiteness: the least of R, G, B): the end of the
dark between the rows, before the tongue's lit surface, the lower teeth or the lower lip's
inner edge, which a wider mouth moves down with the jaw (:meth:`MouthStrips.interior`).
At 0.4 (the lower teeth's level: the reflection reached into the tongue) speaker-e's widest
mouth at gains 1.5-2 showed the tongue's top mirrored, with the split's dark line repeated
below it: a horizontal fold across the mouth (bench/mouth_crop.py,
docs/images/mouth-crop.png)."""

CAVITY_STRETCH = (1.0, 1.6)
"""The gap's half height (output px) over the canvas depth it reflects: from the first the
cavity colour starts to replace the reflection in the gap's middle, from the second it is
all cavity there, and the reflection is drawn over at most the second times its depth,
the rest of the gap's middle being the cavity colour (:meth:`MouthStrips.vertices`,
:meth:`MouthStrips.cavity_weight`). A dark band of a few canvas rows drawn over tens of
output rows repeats each of its rows over several output rows: its horizontal texture
becomes vertical streaks (speaker-b frame 73 at gain 2 before: 2.7-4.3 px of dark reflected
into each half of a 36 px gap)."""

CAVITY_RAMP = 0.015
"""The cavity colour fades in over at least this fraction of the face size from each strip
(the reflection's reach when the canvas has less dark to reflect: a hard edge at the
upper teeth otherwise; :meth:`MouthStrips.vertices`)."""

UPPER_REVEAL_ROOM = 0.6
"""The upper teeth, held to the skull while the upper lip rises past the canvas's, come down
into at most this fraction of the output's gap, so the cavity keeps the rest
(:meth:`MouthStrips.vertices`)."""

UPPER_CROWN_CONTRAST = (0.2, 0.6)
"""The upper teeth a raised lip uncovers more of are the canvas's, held to the skull, once
their whiteness stands this fraction of it above the mouth's darkest: from the first
smoothly to the second (a relative measure: speaker-b's teeth in a dim frame reach 85 of
255 over a cavity at 25; faded, so the teeth do not jump between frames;
:meth:`MouthStrips._crown`)."""

UPPER_CROWN_CENTRE = 16.0
"""Whiteness levels (0..255) added to a row's score at the ends of ``UPPER_CROWN_ROW``'s
range, linearly from 0 at its middle: rows alike (teeth are much the same down their
length) give the middle, not whichever wins by a level, so the row stays put between frames
(:meth:`MouthStrips._crown_row`)."""

UPPER_CROWN_SOFTNESS = 4.0
"""The soft minimum's temperature, in whiteness levels (0..255), over the rows the crown
may continue (:meth:`MouthStrips._crown_row`: the row moves smoothly between frames)."""

UPPER_CROWN_ROW = (0.15, 0.85)
"""The row of the canvas's upper teeth that the crown a raised upper lip uncovers continues
is chosen within these fractions of the way from the upper lip to the split (the lip's
shadow on the teeth, dim, is not chosen); the crown's columns, the teeth and the dark lines between
them, go on upwards, none of it stretched (:meth:`MouthStrips._crown_row`)."""

UPPER_CROWN_MAX = 0.5
"""The crown uncovered is at most this many times the canvas's upper strip high (a lip
raised further would show the gum; beyond it the teeth rise with the lip: at 1.0 speaker-b's
teeth at gain 2 grew to twice their height in the frame; :meth:`MouthStrips.vertices`)."""

REFLECT_DEPTH = 0.5
"""The gap's middle samples the canvas this fraction of the way into the lower strip (the
tongue rather than the lower teeth), at most (:meth:`MouthStrips.vertices`)."""

CAVITY_DEPTH = 0.03
"""The cavity colour fades out as the reflection reaches this fraction of the face size
into the canvas's interior (:meth:`MouthStrips.cavity_weight`)."""

MIN_CAVITY_PIXELS = 40
"""Fewer canvas pixels inside the inner lips than this: the cavity colour is the model's."""


def smoothstep(t: np.ndarray) -> np.ndarray:
    """``3 t^2 - 2 t^3`` of ``t`` clipped to [0, 1]."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _strip(x: list[int], y: list[int]) -> list[list[int]]:
    """Triangles between two vertex chains of equal length sharing their end points."""
    n = len(x)
    out = [[x[0], x[1], y[1]]]
    for k in range(1, n - 2):
        out += [[x[k], x[k + 1], y[k + 1]], [x[k], y[k + 1], y[k]]]
    out.append([x[n - 2], x[n - 1], y[n - 2]])
    return out


def _soft_argmin(v: np.ndarray, t: np.ndarray, softness: float = SPLIT_SOFTNESS) -> float:
    """The soft minimum's position: ``t`` weighted by ``exp(-(v - min v) / softness)``."""
    w = np.exp(-(v - v.min()) / softness)
    return float((w * t).sum() / w.sum())


def _crossing(t: np.ndarray, v: np.ndarray, lim: float, i: int) -> float:
    """Where ``v`` crosses ``lim`` between samples ``i - 1`` and ``i``, interpolated (``t[i]``
    at the first sample)."""
    if i <= 0:
        return float(t[0])
    a = (lim - v[i - 1]) / (v[i] - v[i - 1]) if v[i] != v[i - 1] else 1.0
    return float(t[i - 1] + np.clip(a, 0.0, 1.0) * (t[i] - t[i - 1]))


def _similarity(a: np.ndarray, b: np.ndarray):
    """The least-squares similarity (rotation, scale, shift) taking points ``a`` to ``b``
    ((n, 2) each), as a function of (m, 2) points."""
    ma, mb = a.mean(0), b.mean(0)
    za = (a[:, 0] - ma[0]) + 1j * (a[:, 1] - ma[1])
    zb = (b[:, 0] - mb[0]) + 1j * (b[:, 1] - mb[1])
    k = complex(np.vdot(za, zb) / max(float(np.vdot(za, za).real), 1e-12))

    def apply(p: np.ndarray) -> np.ndarray:
        z = k * ((p[:, 0] - ma[0]) + 1j * (p[:, 1] - ma[1]))
        return np.stack([z.real + mb[0], z.imag + mb[1]], axis=1)

    return apply


class MouthStrips:
    """The inner mouth as rigid teeth and a dark gap (see the module docstring).

    The inner-lip polygon of an 8-point ``mouth_inner`` group in iBUG order (corners at
    positions 0 and 4, upper lip 1-3, lower lip 7-5) is cut along each upper/lower pair
    into strips that meet at the darkest point of the canvas between the lips
    (:meth:`split`: where the teeth meet, or the shadow under the upper teeth of an open
    mouth): the upper one (the upper teeth) hangs from the upper lip without stretching,
    its lower edge held to the skull where the lip rises past the canvas's (the lip
    uncovers more of the crown: a row of the teeth continued, :meth:`_crown`), the lower one
    (the tongue and the lower teeth, which move with the jaw) the lower lip, and the gap
    between them, where the output opens wider than the canvas, is the oral cavity: the dark
    of the canvas below the line where the strips meet, reflected, drawn over at most
    ``CAVITY_STRETCH[1]`` times its depth, and the cavity colour in the gap's middle beyond
    it (:meth:`vertices`). Where the output opens less, the strips keep their height and the
    canvas around that line is left out.
    """

    def __init__(self, template: Template, base_points: np.ndarray, first_vertex: int):
        g = np.asarray(template.groups["mouth_inner"], dtype=np.int64)
        self.corners = (int(g[0]), int(g[4]))
        self.upper = g[[1, 2, 3]]
        self.lower = g[[7, 6, 5]]
        inner = np.isin(template.triangles, g).all(axis=1)
        self.replaced = np.nonzero(inner)[0].astype(np.int32)  # the template's own
        a = first_vertex + np.arange(3)  # below the upper lip
        b = first_vertex + 3 + np.arange(3)  # above the lower lip
        c = first_vertex + 6 + np.arange(3)  # the middle of the gap
        pa = first_vertex + 9 + np.arange(3)  # where the reflection from a ends
        pb = first_vertex + 12 + np.arange(3)  # where the reflection from b ends
        k = first_vertex + 15 + np.arange(3)  # the end of the upper lip's shadow on the teeth
        e = first_vertex + 18 + np.arange(3)  # the end of the crown a raised lip uncovers
        c0, c4 = self.corners
        up = [c0, *self.upper.tolist(), c4]
        ach = [c0, *a.tolist(), c4]
        bch = [c0, *b.tolist(), c4]
        cch = [c0, *c.tolist(), c4]
        pach = [c0, *pa.tolist(), c4]
        pbch = [c0, *pb.tolist(), c4]
        lo = [c0, *self.lower.tolist(), c4]
        kch = [c0, *k.tolist(), c4]
        ech = [c0, *e.tolist(), c4]
        self.upper_tris = np.asarray(
            _strip(up, kch) + _strip(kch, ech) + _strip(ech, ach), np.int32
        )
        # (the cavity weight is 0 at the mouth's corners: giving the triangles between the
        # reflections' ends the middle's weight there too drew the cavity colour as a
        # hard-edged wedge into each corner on speaker-e's frame 122)
        self.gap_tris = np.asarray(
            _strip(ach, pach) + _strip(pach, cch) + _strip(cch, pbch) + _strip(pbch, bch),
            np.int32,
        )
        self.lower_tris = np.asarray(_strip(bch, lo), np.int32)
        self.middle = np.concatenate([c, pa, pb])  # the vertices of the cavity's weight
        self.n_vertices = 21
        # the points that move with the skull (the nose, the eyes' corners): the similarity
        # from the canvas's to the output's carries the upper teeth
        groups = template.groups
        bp = np.asarray(base_points, np.float64)
        skull: list[int] = []
        for name in ("nose_bridge", "nose_base"):
            skull += [int(i) for i in groups.get(name, ())]
        for name in ("right_eye", "left_eye"):
            eye = np.asarray(groups.get(name, ()), np.int64)
            if len(eye):
                skull += [int(eye[np.argmin(bp[eye, 0])]), int(eye[np.argmax(bp[eye, 0])])]
        self.skull = np.asarray(sorted(set(skull)), np.int64)
        self.sign = 1.0
        if self._opening(bp, 1.0).sum() < 0:
            self.sign = -1.0

    @staticmethod
    def applies(template: Template) -> bool:
        g = template.groups.get("mouth_inner") if getattr(template, "groups", None) else None
        return g is not None and len(g) == 8

    def _normal(self, p: np.ndarray, sign: float) -> np.ndarray:
        v = p[self.corners[1]] - p[self.corners[0]]
        n = np.array([-v[1], v[0]]) * sign
        return n / max(float(np.linalg.norm(n)), 1e-9)

    def _opening(self, p: np.ndarray, sign: float) -> np.ndarray:
        n = self._normal(p, sign)
        return (p[self.lower] - p[self.upper]) @ n

    def uncross(self, points: np.ndarray) -> np.ndarray:
        """``points`` with each upper/lower pair whose lips cross (the lower inner lip above
        the upper, as fits and gains give for pressed lips) moved to its midpoint: lips that
        cross are drawn touching, so the lips' triangles do not fold over each other."""
        o = self._opening(points, self.sign)
        if (o >= 0).all():
            return points
        out = points.copy()
        for k in np.nonzero(o < 0)[0]:
            i, j = self.upper[k], self.lower[k]
            out[i] = out[j] = 0.5 * (points[i] + points[j])
        return out

    def split(self, canvas: np.ndarray | None, src: np.ndarray) -> np.ndarray:
        """(3,) float64: where the upper and the lower strips meet in the canvas, as a
        fraction of the way from the upper lip to the lower (the same for the three
        pairs, so the split is straight across the mouth). 0.5 without a canvas or with
        the mouth (nearly) closed.

        Scanning down from the upper inner lip across the mouth (profiles averaged along
        its width, so a gap between two teeth does not count): teeth that start right
        under the upper lip (within ``UPPER_GAP`` of the face size: the lip's thin shadow)
        are the upper teeth and stay in the upper strip when a cavity shows below them
        (they end at least ``UPPER_CAVITY`` of the face size above the lower lip); the
        split is then the darkest line below them (between the two rows when both show),
        never inside them. Otherwise (no teeth; teeth further down: the lower ones seen
        through an open mouth; or one bright run from lip to lip, which two rows meeting
        at a faint line also give) the split is the darkest line across the mouth within
        ``SPLIT_RANGE`` (teeth meet at a dark line; under the upper teeth of an open mouth
        lies its shadow). Both are soft minima (temperature ``SPLIT_SOFTNESS`` in
        luminance), blended by smooth weights of the teeth's distances from the lips."""
        out = np.full(3, 0.5)
        prof = self._profile(canvas, src)
        if prof is None:
            return out
        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        lo, hi = SPLIT_RANGE
        keep = (t >= lo) & (t <= hi)
        f = _soft_argmin(prof[keep], t[keep])
        upper = self._upper_teeth(canvas, src, prof)
        if upper is not None:
            f_up, w = upper
            f = w * f_up + (1.0 - w) * f
        out[:] = f
        return out

    def _upper_teeth(
        self, canvas: np.ndarray, src: np.ndarray, lum: np.ndarray
    ) -> tuple[float, float] | None:
        """(split, weight): the split below the first run of teeth scanning down from the
        upper inner lip, and how surely that run is the upper teeth with a cavity below
        (``UPPER_GAP``, ``UPPER_CAVITY``); None without teeth or when the run reaches the
        lower lip."""
        wh = self._profile(canvas, src, white=True)
        lo_c, hi_c = UPPER_TEETH_CONTRAST
        if wh is None or wh.max() - wh.min() <= lo_c:
            return None
        sure = float(smoothstep(np.asarray((wh.max() - wh.min() - lo_c) / (hi_c - lo_c))))
        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        # (there is a first teeth sample: max > the level)
        bright, lim, i0, _, w = self._teeth_start(wh, src)
        ends = np.nonzero(~bright[i0:])[0]
        if len(ends) == 0:  # the teeth reach the lower lip: not told from two rows meeting
            return None
        i1 = i0 + int(ends[0])  # the first sample below the run
        t1 = _crossing(t, wh, lim, i1)
        nxt = np.nonzero(bright[i1:])[0]  # the next run (the lower teeth), if any
        i2 = i1 + int(nxt[0]) if len(nxt) else SPLIT_SAMPLES
        f_up = max(_soft_argmin(lum[i1:i2], t[i1:i2]), t1)
        # and a cavity below them, not just the lower lip's edge (two rows meeting at a
        # faint line read as one run down to the lower lip's shadow)
        c0, c1 = UPPER_CAVITY
        w *= float(smoothstep(np.asarray((self._face_fraction(src, 1.0 - t1) - c0) / (c1 - c0))))
        return float(np.clip(f_up, 0.0, 1.0)), w * sure

    def _face_fraction(self, src: np.ndarray, t: float) -> float:
        """How far ``t`` of the way across the mouth is, in face sizes (the pairs' mean
        opening)."""
        o = float(np.maximum(self._opening(src, self.sign), 0.0).mean())
        fs = max(face_size(src), 1e-9)
        return t * o / fs

    def _teeth_start(
        self, wh: np.ndarray, src: np.ndarray, until: float = 1.0
    ) -> tuple[np.ndarray, float, int, float, float]:
        """Scanning the whiteness profile ``wh`` down from the upper inner lip: (which
        samples are teeth, from ``UPPER_TEETH_LEVEL`` of the way from the darkest to the
        whitest; that level; the first teeth sample; where the profile crosses the level
        there, a fraction of the way down, at most ``until``; how surely teeth starting there
        hang from the lip, within ``UPPER_GAP`` of the face size under it). The split's upper
        teeth (:meth:`_upper_teeth`) and the crown (:meth:`_crown`) start alike."""
        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        lim = wh.min() + UPPER_TEETH_LEVEL * (wh.max() - wh.min())
        bright = wh > lim
        i0 = int(np.argmax(bright))
        t0 = min(_crossing(t, wh, lim, i0), until)
        g0, g1 = UPPER_GAP
        hang = 1.0 - float(smoothstep(np.asarray((self._face_fraction(src, t0) - g0) / (g1 - g0))))
        return bright, lim, i0, t0, hang

    def _profile(
        self,
        canvas: np.ndarray | None,
        src: np.ndarray,
        per_pair: bool = False,
        white: bool = False,
    ) -> np.ndarray | None:
        """(SPLIT_SAMPLES,) float64: the canvas's luminance (0..1) across the mouth, from
        the upper inner lip to the lower, averaged along its width and smoothed (with
        ``white``, its whiteness: the least of R, G, B); with ``per_pair``,
        (SPLIT_SAMPLES, 3): its whiteness around each upper/lower pair's line. None
        without a canvas or with the mouth (nearly) closed."""
        prof = self._profiles(canvas, src)
        if prof is None:
            return None
        if per_pair:
            return prof[:, 2:5]
        return prof[:, 1] if white else prof[:, 0]

    def _profiles(self, canvas: np.ndarray | None, src: np.ndarray) -> np.ndarray | None:
        """(SPLIT_SAMPLES, 5) float64: :meth:`_profile`'s luminance, whiteness and the
        three pairs' whiteness as columns, computed together (inside :meth:`vertices`, once
        per frame); None without a canvas or with the mouth (nearly) closed."""
        if canvas is None:
            return None
        memo = getattr(self, "_memo", None)
        if memo is not None and memo[0] is canvas and memo[1] is src and memo[3] is not None:
            return memo[3]
        if self._opening(src, self.sign).mean() < 4.0:
            return None
        rgb = self._samples(canvas, src)
        # the whiteness (the least channel: teeth are bright in all three, a pink tongue
        # is not), and the luminance
        lum = rgb @ [0.299, 0.587, 0.114]
        wh = rgb.min(axis=2)
        cols = [lum.mean(axis=1), wh.mean(axis=1)]
        # per pair: around each pair's line (a third of a segment each side)
        cols += [wh[:, max(0, 6 * k - 2) : 6 * k + 3].mean(1) for k in range(3)]
        prof = np.stack(cols, axis=1) / 255.0
        for _ in range(2):  # the ends repeated (np.pad's "edge", at a tenth of its cost)
            prof = np.concatenate([prof[:1], prof, prof[-1:]])
            prof = 0.25 * prof[:-2] + 0.5 * prof[1:-1] + 0.25 * prof[2:]
        memo = getattr(self, "_memo", None)
        if memo is not None and memo[0] is canvas and memo[1] is src:
            self._memo = (*memo[:3], prof)
        return prof

    def _samples(self, canvas: np.ndarray, src: np.ndarray) -> np.ndarray:
        """(SPLIT_SAMPLES, 13, 3) float64: the canvas across the mouth, bilinear, along
        each line from the upper inner lip to the lower (7 points per segment between the
        three pairs). Inside :meth:`vertices` the three profiles of one frame share them."""
        memo = getattr(self, "_memo", None)
        if memo is not None and memo[0] is canvas and memo[1] is src:
            return memo[2]
        import cv2

        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        up, low = src[self.upper], src[self.lower]  # (3, 2) each
        rows = up[None] + t[:, None, None] * (low - up)[None]  # (n_t, 3, 2)
        s = np.linspace(0.0, 1.0, 7)[:-1]
        pts = [
            rows[:, k][:, None] + s[None, :, None] * (rows[:, k + 1] - rows[:, k])[:, None]
            for k in range(2)
        ]
        pts = np.concatenate([*pts, rows[:, 2][:, None]], axis=1)  # (n_t, 13, 2)
        xy = pts.astype(np.float32).reshape(1, -1, 2)
        rgb = cv2.remap(canvas, xy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        rgb = rgb.reshape(len(t), -1, 3).astype(np.float64)
        if getattr(self, "_memo_on", False):
            self._memo = (canvas, src, rgb, None)
        return rgb

    def interior(self, canvas: np.ndarray | None, src: np.ndarray, f: np.ndarray) -> np.ndarray:
        """(3,) float64: per upper/lower pair, the fraction of the lower strip, from the
        split down, that stays dark (before the whiteness, the least of R, G, B, gets
        ``CAVITY_LEVEL`` of the way from the darkest so far to the whitest below the split:
        the tongue's lit surface, the lower teeth, the lower lip), less two samples: what
        the gap may reflect (0 without a profile)."""
        prof = self._profile(canvas, src, per_pair=True)
        out = np.zeros(3)
        if prof is None:
            return out
        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        step = t[1]
        for k in range(3):
            f0 = float(f[k])
            below = t >= f0
            v = prof[below, k]
            lim = np.minimum.accumulate(v) + CAVITY_LEVEL * (v.max() - v.min())
            over = np.nonzero(v > lim)[0]
            t_lim = 1.0
            if len(over):  # the crossing, interpolated between samples (no frame-to-frame jumps)
                i = int(over[0])
                t_lim = float(t[below][i])
                if i > 0:
                    a = (lim[i] - v[i - 1]) / max(v[i] - v[i - 1], 1e-9)
                    t_lim -= (1.0 - float(np.clip(a, 0.0, 1.0))) * step
                t_lim -= 2 * step
            out[k] = np.clip((t_lim - f0) / max(1.0 - f0, 1e-9), 0.0, 1.0)
        return out

    def vertices(
        self,
        src: np.ndarray,
        dst: np.ndarray,
        base: np.ndarray,
        canvas: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The 21 strip vertices (3 below the upper teeth, 3 above the lower strip, 3 in
        the gap's middle, 3 where the reflection from the upper strip ends, 3 where the
        one from the lower strip ends, 3 where the upper lip's shadow on the teeth ends, 3
        where the crown a raised lip uncovers ends) in the canvas, the output and the base
        frame, each (21, 2) float64, and how far (canvas px, (3,)) the gap's middle reaches
        into the canvas's interior."""
        self._memo_on, self._memo = True, None  # the three profiles share their samples
        try:
            return self._vertices(src, dst, base, canvas)
        finally:
            self._memo_on, self._memo = False, None

    def _vertices(self, src, dst, base, canvas):
        o_c = np.maximum(self._opening(src, self.sign), 0.0)
        o_d = np.maximum(self._opening(dst, self.sign), 0.0)
        h = np.minimum(o_c, o_d)  # the strips' heights together (across the mouth), px
        f = self.split(canvas, src)
        teeth = self._crown(canvas, src, f)
        h_u = f * h
        h_l = h - h_u
        u, lo = self.upper, self.lower

        def along(p: np.ndarray, px: np.ndarray, o: np.ndarray) -> np.ndarray:
            # the points ``px`` (across the mouth) down from the upper lip, on the segment
            # between the lips (its middle where the lips touch)
            t = np.where(o > 1e-9, px / np.maximum(o, 1e-9), 0.5)[:, None]
            return p[u] + t * (p[lo] - p[u])

        def cut(p: np.ndarray, o: np.ndarray) -> np.ndarray:
            # the points a strip's height from each lip, on the segment between them
            a = along(p, h_u, o)
            b = along(p, o - h_l, o)
            return np.concatenate([a, b, 0.5 * (a + b)])

        s = cut(src, o_c)
        d = cut(dst, o_d)
        b = cut(base, o_c)  # the base frame follows the canvas's fractions
        # the upper teeth are fixed to the skull: where the upper lip rises past the
        # canvas's (its teeth's lower edge would rise with it, away from the nose), they
        # keep their place under the nose and the lip uncovers more of their crown: the
        # row UPPER_CROWN_ROW down their run continued upwards (k to e), under the lip's
        # own shadow (up to k), never a stretch; within UPPER_REVEAL_ROOM of the gap
        extra, k_px = self._reveal(src, dst, s[0:3], d[0:3], o_c, o_d, h, h_u, teeth)
        d[0:3] = along(dst, h_u + extra, o_d)
        d[6:9] = 0.5 * (d[0:3] + d[3:6])
        o_g = o_d - extra  # the output's opening the gap is drawn over
        # the gap samples the canvas's dark interior below the split (before the tongue's
        # lit surface, the lower teeth, the lower lip: interior), reflected: it runs from
        # the split line down into it and back, so it has the frame's own texture and
        # colour and meets both strips without a step. Each reflection is drawn over at
        # most CAVITY_STRETCH[1] times its canvas depth (vertices pa, pb); between them the
        # gap is the cavity colour (cavity_weight), not a few canvas rows repeated
        r = np.minimum(self.reflection(o_c, o_g, f), self.interior(canvas, src, f))
        s[6:9] = s[3:6] + r[:, None] * (src[lo] - s[3:6])
        depth = r * (1.0 - f) * np.minimum(o_c, o_d)  # canvas px
        half = 0.5 * np.maximum(o_g - o_c, 0.0)
        # (one reach across the mouth, from the pairs' least depth: the cavity's edge runs
        # along the lips, where the pairs' own reaches drew it as a zigzag; at least
        # CAVITY_RAMP of the face size, over which the cavity colour fades in)
        fs = max(face_size(src), 1e-9)
        reach_px = max(CAVITY_STRETCH[1] * float(depth.min()), CAVITY_RAMP * fs)
        reach = np.clip(reach_px / np.maximum(half, 1e-9), 0.0, 1.0)
        reach = np.where(half > 1e-9, reach, 1.0)[:, None]
        k_s = along(src, k_px, o_c)
        k_d = along(dst, k_px, o_d)
        k_b = along(base, k_px, o_c)
        s = np.concatenate([s, s[6:9], s[6:9], k_s, k_s])
        d = np.concatenate(
            [
                d,
                d[0:3] + reach * (d[6:9] - d[0:3]),
                d[3:6] + reach * (d[6:9] - d[3:6]),
                k_d,
                along(dst, k_px + extra, o_d),
            ]
        )
        b = np.concatenate([b, b[6:9], b[6:9], k_b, k_b])
        return s, d, b, depth

    def _crown(
        self, canvas: np.ndarray | None, src: np.ndarray, f: np.ndarray
    ) -> tuple[float, float] | None:
        """(weight, row): how surely the canvas's upper strip (above the split ``f``) holds
        the upper teeth hanging from the lip, and the row their crown continues
        (:meth:`_crown_row`, a fraction of the way from the upper lip to the lower); None
        without teeth. The teeth are the whitest across the mouth (the least of R, G, B;
        from ``UPPER_TEETH_LEVEL`` of the way from the darkest), start within
        ``UPPER_GAP`` of the face size under the lip, and the weight fades in with their
        contrast (``UPPER_CROWN_CONTRAST``)."""
        wh = self._profile(canvas, src, white=True)
        if wh is None:
            return None
        c0, c1 = UPPER_CROWN_CONTRAST
        rel = (wh.max() - wh.min()) / max(float(wh.max()), 1e-9)
        w = float(smoothstep(np.asarray((rel - c0) / (c1 - c0))))
        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        f_mean = float(f.mean())
        bright, _, i0, _, hang = self._teeth_start(wh, src, until=f_mean)
        if w <= 0.0 or not bright[i0] or t[i0] >= f_mean:  # no teeth above the split
            return None
        w *= hang
        return w, self._crown_row(canvas, src, f_mean)

    def _crown_row(self, canvas: np.ndarray, src: np.ndarray, f: float) -> float:
        """The row of the upper teeth (a fraction of the way down the mouth) that a crown
        uncovered above them continues: of the rows within ``UPPER_CROWN_ROW`` of the way
        from the upper lip to the split ``f``, sampled along the mouth at 1 px,
        the one that is bright (its median whiteness the rows' highest: teeth, not the dark
        below them) and even (its brightest part standing least above its median: a
        catch-light on a tooth continued upwards is a streak), nearest the range's middle
        among rows alike (``UPPER_CROWN_CENTRE``), as a soft minimum
        (``UPPER_CROWN_SOFTNESS``) so the row moves smoothly between frames."""
        import cv2

        lo, hi = UPPER_CROWN_ROW
        u = np.linspace(0.0, 1.0, 9)
        rows = (lo + u * (hi - lo)) * f
        up, low = src[self.upper], src[self.lower]
        p = up[None] + rows[:, None, None] * (low - up)[None]  # (9, 3, 2)
        width = float(np.linalg.norm(p[0, 2] - p[0, 0]))
        n = int(np.clip(np.ceil(width), 8, 1024))
        s = np.linspace(0.0, 2.0, n)
        k = np.minimum(s.astype(int), 1)
        frac = (s - k)[None, :, None]
        pts = p[:, k] + frac * (p[:, k + 1] - p[:, k])  # (9, n, 2), along each row
        xy = pts.astype(np.float32).reshape(1, -1, 2)
        rgb = cv2.remap(canvas, xy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        wh = rgb.reshape(len(rows), n, 3).min(axis=2).astype(np.float64)
        m = max(1, n // 10)  # the middle 80% along the mouth (the corners are lip)
        wh = wh[:, m:-m]
        wh.sort(axis=1)
        m_ = wh.shape[1]
        med = wh[:, m_ // 2]
        score = (wh[:, min(m_ - 1, int(0.98 * m_))] - med) + (med.max() - med)
        score = score + UPPER_CROWN_CENTRE * np.abs(u - 0.5)  # ties: the range's middle
        return _soft_argmin(score, rows, UPPER_CROWN_SOFTNESS)

    def _reveal(self, src, dst, a_src, a_dst, o_c, o_d, h, h_u, teeth):
        """(extra, k): per pair, how far (px across the mouth) the upper teeth come down
        from under the drawn upper lip past the canvas's strip, held to the skull, and how
        far below the lip the crown's continued row starts (the lip's shadow above it)."""
        zero = np.zeros(3)
        if teeth is None or len(self.skull) < 3:
            return zero, zero
        w, row = teeth
        # the crown's row, and the lip's shadow above it, inside the upper strip
        k_px = np.minimum(row * o_c, h_u)
        held = _similarity(src[self.skull], dst[self.skull])(a_src)
        n = self._normal(dst, self.sign)
        extra = (held - a_dst) @ n  # how far below the lip-carried strip the skull puts it
        room = UPPER_REVEAL_ROOM * np.maximum(o_d - h, 0.0)
        crown = UPPER_CROWN_MAX * h_u  # (then the gum would show)
        return w * np.clip(extra, 0.0, np.minimum(room, crown)), k_px

    def gap_half(self, d: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """(3,) float64: half the height per pair (output px, across the mouth) of the gap
        the strip vertices ``d`` (:meth:`vertices`) leave between the rows."""
        n = self._normal(dst, self.sign)
        return 0.5 * np.maximum((d[3:6] - d[0:3]) @ n, 0.0)

    def reflection(self, o_c: np.ndarray, o_d: np.ndarray, f: np.ndarray) -> np.ndarray:
        """(3,) float64: how far into the canvas's lower strip the gap's middle samples, as a
        fraction of that strip (0 where the output does not open wider than the canvas)."""
        o_c = np.maximum(o_c, 0.0)
        h = np.minimum(o_c, np.maximum(o_d, 0.0))
        h_l = (1.0 - f) * h
        gap = np.maximum(o_d - h, 0.0)
        depth = np.minimum(0.5 * gap, REFLECT_DEPTH * h_l)
        return np.where(h_l > 1e-9, depth / np.maximum(h_l, 1e-9), 0.0)

    def half_gap(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """(3,) float64: half the gap's height per pair (output px): how far the output
        opens wider than the canvas, halved (0 where it does not)."""
        o_c = np.maximum(self._opening(src, self.sign), 0.0)
        o_d = np.maximum(self._opening(dst, self.sign), 0.0)
        return 0.5 * np.maximum(o_d - o_c, 0.0)

    @staticmethod
    def cavity_weight(
        depth: np.ndarray, scale: float, half_gap: np.ndarray | None = None
    ) -> np.ndarray:
        """(3,) float64: the cavity colour's weight at the gap's middle vertices for the
        reflection's ``depth`` into the canvas (px): 1 below a pixel (a closed mouth in the
        canvas has no interior to show), 0 from ``CAVITY_DEPTH * scale`` px on; and, with
        the gap's ``half_gap`` (output px), at least the weight of the reflection's stretch
        ``half_gap / depth`` (0 up to ``CAVITY_STRETCH[0]``, 1 from ``CAVITY_STRETCH[1]``:
        a few canvas rows drawn over many output rows are streaks)."""
        depth = np.asarray(depth, np.float64)
        keep = smoothstep((depth - 1.0) / max(CAVITY_DEPTH * scale, 1e-9))
        if half_gap is not None:
            stretch = np.asarray(half_gap, np.float64) / np.maximum(depth, 1e-9)
            lo, hi = CAVITY_STRETCH
            keep = keep * (1.0 - smoothstep((stretch - lo) / (hi - lo)))
        return 1.0 - keep


def cavity_colour(
    canvas: np.ndarray, canvas_points: np.ndarray, strips: MouthStrips, fallback: np.ndarray
) -> np.ndarray:
    """(3,) float64 in [0, 1]: the colour of the oral cavity, the mean of the darkest
    quarter of the canvas's pixels inside its inner-lip polygon (``fallback`` when it holds
    fewer than ``MIN_CAVITY_PIXELS``)."""
    import cv2

    c0, c4 = strips.corners
    poly = canvas_points[[c0, *strips.upper.tolist(), c4, *strips.lower[::-1].tolist()]]
    x0, y0 = np.floor(poly.min(0)).astype(int)
    x1, y1 = np.ceil(poly.max(0)).astype(int) + 1
    h, w = canvas.shape[:2]
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return np.asarray(fallback, np.float64)
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillPoly(mask, [np.round((poly - [x0, y0]) * 16).astype(np.int32)], 1, shift=4)
    px = canvas[y0:y1, x0:x1][mask.astype(bool)]
    if len(px) < MIN_CAVITY_PIXELS:
        return np.asarray(fallback, np.float64)
    lum = px.astype(np.float64) @ [0.299, 0.587, 0.114]
    k = max(1, len(px) // 4)
    dark = px[np.argpartition(lum, k - 1)[:k]]
    return dark.mean(0) / 255.0
