"""The studies layer: one :class:`~experiments.studies.study.Study` per file, the constants they share
(:mod:`experiments.studies.common`), and :data:`STUDIES`, which the command line serves."""

from experiments.studies import (
    ablation,
    analysis,
    attack_labels,
    comparison,
    multi_agent,
    multi_agent_scaling,
    networks,
    paper,
    paper_settings,
    path_length,
    reward_design,
    robustness,
    safety_head,
    threshold_rules,
)
from experiments.studies.study import Study

#: Every study, by the name ``python -m experiments`` takes.
STUDIES: dict[str, Study] = {
    module.STUDY.name: module.STUDY
    for module in (
        paper,
        threshold_rules,
        robustness,
        attack_labels,
        networks,
        paper_settings,
        comparison,
        multi_agent,
        multi_agent_scaling,
        path_length,
        analysis,
        ablation,
        safety_head,
        reward_design,
    )
}
