"""Evaluation of the perception policy (paper "Metrics"): ScanNet-protocol AP, recognition rate;
confident instances on the background (which AP leaves out)."""

from perception.evaluation.ap import background_instances, evaluate, recognition_rate

__all__ = ["background_instances", "evaluate", "recognition_rate"]
