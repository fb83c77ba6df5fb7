"""Learning from the controllers: the distillation of NLDMPF into a student (:mod:`policies.learning.distillation`).
"""

from policies.learning.distillation import (
    SAFETY_LOSSES,
    TARGETS,
    DistillConfig,
    distill,
    expert_episode,
    fit_student,
    intrusion_excess,
    predicted_intrusion,
    run_in_order,
    safety_finetune,
)

__all__ = ["SAFETY_LOSSES", "TARGETS", "DistillConfig", "distill", "expert_episode", "fit_student",
           "intrusion_excess", "predicted_intrusion", "run_in_order", "safety_finetune"]
