"""Evaluation against ground truth: metrics (:mod:`.metrics`), training-free baselines
(:mod:`.baselines`), the harness and experiments (:mod:`.experiments`) and reports
(:mod:`.report`). Run with ``clipfields eval EXPERIMENT``."""
