"""Evaluation against ground truth: metrics (:mod:`.metrics`), training-free baselines
(:mod:`.baselines`), the field as a method (:mod:`.field_method`), the APC scene's protocol
(:mod:`.apc`) and the query-table evaluation (:mod:`.queries`). The paper's experiments, the
harness over these, live beside the package: ``python -m experiments EXPERIMENT`` from the
repository root (``experiments/``)."""
