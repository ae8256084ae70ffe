"""Text colours the panels use that stay readable on the window's palette.

Hints, captions and status words were light greys (#909090-#a0a0a0, 2.3-2.6:1 against the
light window colour) and coloured words the canvas colours (the frame-selection note in
yellow, 1.3:1); at 1080p in 10 px type they were hard to read, the dlib licence note among
them. Here a hint is the window text blended towards the window colour, and a coloured word
keeps its hue but is darkened (or, on a dark palette, lightened) until it has at least
:data:`MIN_CONTRAST` against the window colour (WCAG 2's ratio for body text).
"""

from __future__ import annotations

from collections.abc import Sequence

MIN_CONTRAST = 4.5
"""WCAG 2 AA contrast for normal text."""

HINT_FONT = "font-size: 11px;"
"""The small type of hints and captions (10 px was below the window's 12-13 px by more
than a step)."""


def _luminance(rgb: Sequence[int]) -> float:
    def lin(c: float) -> float:
        c = c / 255.0
        return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4

    r, g, b = (lin(float(v)) for v in rgb[:3])
    return 0.2126 * r + 0.7152 * g + 0.0722 * b


def contrast(a: Sequence[int], b: Sequence[int]) -> float:
    """WCAG 2 contrast ratio of two RGB colours (1 to 21)."""
    la, lb = _luminance(a), _luminance(b)
    hi, lo = max(la, lb), min(la, lb)
    return (hi + 0.05) / (lo + 0.05)


def _hex(rgb: Sequence[int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(round(v)) for v in rgb[:3]))


def _palette_rgb() -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """(window, window text) colours of the application's palette (Fusion's light ones
    without an application)."""
    from PySide6.QtGui import QPalette
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance()
    if app is None:
        return (239, 239, 239), (0, 0, 0)
    pal = app.palette()
    w = pal.color(QPalette.ColorRole.Window)
    t = pal.color(QPalette.ColorRole.WindowText)
    return (w.red(), w.green(), w.blue()), (t.red(), t.green(), t.blue())


def window_rgb() -> tuple[int, int, int]:
    return _palette_rgb()[0]


def readable(rgb: Sequence[int], background: Sequence[int] | None = None) -> str:
    """``rgb`` as a ``#rrggbb`` of the same hue with at least :data:`MIN_CONTRAST` against
    ``background`` (default: the window colour): mixed towards black on a light
    background, towards white on a dark one, in small steps until it reads."""
    bg = tuple(background) if background is not None else window_rgb()
    target = (0, 0, 0) if _luminance(bg) > 0.18 else (255, 255, 255)
    c = [float(v) for v in rgb[:3]]
    for k in range(21):
        t = k / 20
        mixed = [(1 - t) * v + t * g for v, g in zip(c, target, strict=True)]
        mixed = [round(v) for v in mixed]
        if contrast(mixed, bg) >= MIN_CONTRAST:
            return _hex(mixed)
    return _hex(target)


def hint_colour() -> str:
    """The colour of a hint or caption: quieter than the text, still readable."""
    window, text = _palette_rgb()
    return readable([0.45 * w + 0.55 * t for w, t in zip(window, text, strict=True)], window)
