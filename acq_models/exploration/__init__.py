"""Active haptic exploration with touch attention (thesis ch. 7).

- :mod:`.perception`: pi_per, texture/compliance likelihoods per material;
- :mod:`.inhibition`, :mod:`.uncertainty`, :mod:`.saliency`: the per-cell terms;
- :mod:`.icp` and :mod:`.shape_prior`: pi_obj, template matching with a Beta
  confidence, and the shape prior over cells;
- :mod:`.target`: pi_tar, the fused posterior over cells whose MAP is the next touch;
- :mod:`.loop`: one exploration run and its performance measure Gamma;
- :mod:`.experiments`: many paired runs, summaries;
- :mod:`.live`: the same policies on a lab's live streams.

See docs/exploration.md.
"""
