"""Evaluation of policies, by the names the notebooks, tests and training use (the code is in
:mod:`efold_lib.evaluation`):

================================================  ===========================================================
module                                            what
================================================  ===========================================================
:mod:`efold_lib.evaluation.rollouts`              :func:`rollout`, training's :func:`sequential_validation`
                                                  and :func:`standard_episodes`
:mod:`efold_lib.evaluation.trials`                the protocols' constants and single trials
:mod:`efold_lib.evaluation.parallel`              :func:`run_trials`: here, spawned processes or Ray
:mod:`efold_lib.evaluation.protocols`             the paper's test protocols (Tables II and III) and JSON
:mod:`efold_lib.evaluation.selection`             :func:`rank_policies`, :func:`screen_policies`
:mod:`efold_lib.evaluation.reporting`             result JSONs and the markdown tables
:mod:`efold_lib.evaluation.speed`                 :func:`block_speed`: how fast a policy turns the block
:mod:`efold_lib.evaluation.anticipation`          the anticipation comparison: :class:`LeadPolicy`,
                                                  :class:`AutoLeadPolicy`, the motion suite, :func:`delay_steps`
:mod:`efold_lib.evaluation.cli`                   ``python -m efold_lib evaluate | track | tables``
================================================  ===========================================================

Shared helpers (``DT``, seed ranges, :func:`json_safe`, :func:`write_json`) are in :mod:`efold_lib.common`.
"""

from __future__ import annotations

from efold_lib.common import SCREEN_SEED, SELECTION_SEED, SUCCESS_THRESHOLDS, json_safe, machine_info, write_json
from efold_lib.evaluation.anticipation import (
    ANTICIPATE_SEED,
    AutoLeadPolicy,
    LeadPolicy,
    delay_steps,
    motion_suite,
    policy_from_spec,
)
from efold_lib.evaluation.anticipation import compare as compare_anticipation
from efold_lib.evaluation.parallel import ENGINES, TrialRunner, policy_payload, run_trials
from efold_lib.evaluation.protocols import (
    SinusoidCondition,
    SinusoidResult,
    StepResult,
    evaluate_policy,
    run_protocol,
    sinusoid_protocol,
    standard_protocol,
    step_protocol,
    track_goals,
    validation_protocol,
)
from efold_lib.evaluation.reporting import (
    TABLE_POLICIES,
    PaperTables,
    available_table_policies,
    format_tables,
    load_paper_tables,
    load_results,
    table_rows,
    write_results,
    write_tables,
)
from efold_lib.evaluation.rollouts import (
    Rollout,
    StandardResult,
    ValidationResult,
    rollout,
    sequential_validation,
    standard_episodes,
)
from efold_lib.evaluation.selection import ScreenGate, rank_policies, screen_failures, screen_policies
from efold_lib.evaluation.trials import (
    DEFAULT_SEED,
    DEFAULT_TRIALS,
    PROTOCOLS,
    SINUSOID_CONDITIONS,
    SINUSOID_STEPS,
    SINUSOID_TRIALS,
    STANDARD_TRIALS,
    STEP_KEYS,
    STEP_ONSET,
    STEP_STEPS,
    STEP_TARGET,
    STEP_TRIALS,
    TRACKING_KEYS,
    VALIDATION_TRIALS,
    EnvCache,
    PolicySpec,
    policy_label,
    resolve_policy,
    sinusoid_trial,
    standard_trial,
    step_response,
    step_trial,
    validation_trial,
)
from efold_lib.goals import Sinusoid, Step

THRESHOLDS = SUCCESS_THRESHOLDS
"""The success thresholds (rad), by their old name here."""
_screen_failures = screen_failures

__all__ = [
    "ANTICIPATE_SEED",
    "AutoLeadPolicy",
    "LeadPolicy",
    "compare_anticipation",
    "delay_steps",
    "motion_suite",
    "policy_from_spec",
    "DEFAULT_SEED",
    "DEFAULT_TRIALS",
    "ENGINES",
    "PROTOCOLS",
    "SCREEN_SEED",
    "SELECTION_SEED",
    "SINUSOID_CONDITIONS",
    "SINUSOID_STEPS",
    "SINUSOID_TRIALS",
    "STANDARD_TRIALS",
    "STEP_KEYS",
    "STEP_ONSET",
    "STEP_STEPS",
    "STEP_TARGET",
    "STEP_TRIALS",
    "TABLE_POLICIES",
    "THRESHOLDS",
    "TRACKING_KEYS",
    "VALIDATION_TRIALS",
    "EnvCache",
    "PaperTables",
    "PolicySpec",
    "Rollout",
    "ScreenGate",
    "Sinusoid",
    "SinusoidCondition",
    "SinusoidResult",
    "StandardResult",
    "Step",
    "StepResult",
    "TrialRunner",
    "ValidationResult",
    "available_table_policies",
    "evaluate_policy",
    "format_tables",
    "json_safe",
    "load_paper_tables",
    "load_results",
    "machine_info",
    "policy_label",
    "policy_payload",
    "rank_policies",
    "resolve_policy",
    "rollout",
    "run_protocol",
    "run_trials",
    "screen_failures",
    "screen_policies",
    "sequential_validation",
    "sinusoid_protocol",
    "sinusoid_trial",
    "standard_episodes",
    "standard_protocol",
    "standard_trial",
    "step_protocol",
    "step_response",
    "step_trial",
    "table_rows",
    "track_goals",
    "validation_protocol",
    "validation_trial",
    "write_json",
    "write_results",
    "write_tables",
]
