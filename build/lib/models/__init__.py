"""Grasp-primitive and softness models on imported recordings.

- :mod:`models.grasp` (windows, region means, levels, histogram model) and
  :mod:`models.tasks` (primitive transition model per task);
- :mod:`models.softness` (contact features, press fits, per-material
  Gaussians) and :mod:`models.haptic_grid` (probabilistic haptic map);
- :mod:`synthetic.scenarios`: simulated experiments as signal sources;
- :mod:`models.exploration`: active haptic exploration with touch attention (docs/exploration.md);
- ``handle grasp ...`` / ``handle softness ...`` in :mod:`models.cli`, ``handle explore ...`` in
  :mod:`models.exploration.cli`.

See docs/models.md.
"""
