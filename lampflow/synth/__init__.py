"""Synthetic surveys with ground truth (issue 4): ``lampflow synth SCENE --out DIR``.

:func:`write_survey` renders a scene of :data:`SCENES` into a survey directory that
``lampflow run DIR/survey.yaml`` processes unchanged (layout: :mod:`lampflow.synth.survey`).
Modules: :mod:`.scenes` (rooms, lamps, clutter, routes), :mod:`.build` (triangles,
radiance encoding, lamp perturbations), :mod:`.trajectory` (walk, pose sensor),
:mod:`.renderer` (frames + per-frame ground truth), :mod:`.effects` (camera effects),
:mod:`.gbxml_io` (gbXML of the rooms).
"""
from .scenes import SCENE_BUILDERS
from .survey import write_survey

#: Names of the available scenes.
SCENES: tuple[str, ...] = tuple(SCENE_BUILDERS)

__all__ = ["SCENES", "write_survey"]
