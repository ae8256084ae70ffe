"""The panels the main window docks (docs/dev/QT_SPEC.md).

Each panel is ``class XPanel(QWidget)`` with ``__init__(self, ctx, parent=None)`` and a class
attribute ``title``. Optional class attributes the main window reads:

``dock_area``
    ``"centre"`` (the big area, tabbed with the other centre panels), ``"right"`` or
    ``"bottom"``; default ``"right"``.
``shortcut``
    A key sequence string for the View menu entry that shows the panel (e.g. ``"Ctrl+1"``).

Add a panel by importing it here and appending it to ``PANELS`` (in the order the docks
should appear; the first centre panel is raised at start).
"""

from studio.qt.panels.export import ExportPanel
from studio.qt.panels.labelling import LabellingPanel
from studio.qt.panels.model import ModelPanel
from studio.qt.panels.parameters import ParametersPanel
from studio.qt.panels.tracking import TrackingPanel

PANELS: list[type] = [LabellingPanel, TrackingPanel, ModelPanel, ParametersPanel, ExportPanel]
