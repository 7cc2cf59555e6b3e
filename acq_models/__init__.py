"""Grasp-primitive and softness models on imported recordings.

- :mod:`acq_models.grasp` (windows, region means, levels, histogram model) and
  :mod:`acq_models.tasks` (primitive transition model per task);
- :mod:`acq_models.softness` (contact features, press fits, per-material
  Gaussians) and :mod:`acq_models.haptic_grid` (probabilistic haptic map);
- :mod:`acq_synthetic.scenarios`: simulated experiments as signal sources;
- :mod:`acq_models.exploration`: active haptic exploration with touch attention (docs/exploration.md);
- ``handle grasp ...`` / ``handle softness ...`` in :mod:`acq_models.cli`, ``handle explore ...`` in
  :mod:`acq_models.exploration.cli`.

See docs/models.md.
"""
