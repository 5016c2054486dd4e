"""Evaluation of the perception policy (paper "Metrics"): ScanNet-protocol AP, recognition rate."""

from perception.evaluation.ap import evaluate, recognition_rate

__all__ = ["evaluate", "recognition_rate"]
