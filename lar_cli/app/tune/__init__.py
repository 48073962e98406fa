"""``lar tune``: a method's hyper-parameters chosen on validation by random search, on Optuna.

The paper chose every method's hyper-parameters "for overall accuracy on a validation set
through iterative search over random combinations" (Bergstra & Bengio 2012). A study here is
one (data file, method, T): each trial draws a config from the method's declared search space
(``option(space=...)`` in :mod:`lar_cli.training.configs`, narrowed or replaced by ``--space``),
trains it through :func:`lar_cli.training.train_run` -- the very function ``lar train`` runs --
and scores it by its validation accuracy at T. The test split is never opened: the data file is
opened with train and val only (:data:`TUNING_SPLITS`), and so is every trial's.

Optuna keeps the study (a journal file in the study's folder by default, or a database URL that
workers on several machines share); it is why a rerun continues, why a trial whose worker was
killed is marked failed instead of poisoning the study, and why ``tpe`` is one word away. The
workers are local processes (``--jobs``) or SLURM jobs through submitit (``--launcher slurm``).
"""

from lar_cli.app.tune.command import STUDY_SETTINGS, TuneOptions, TuneResult, study_settings, tune
from lar_cli.app.tune.outputs import best_config, find_studies, read_best, summary_table, write_outputs
from lar_cli.app.tune.space import SearchSpace, build_space, declared_space, read_space_file
from lar_cli.app.tune.study import (
    JOURNAL,
    SAMPLERS,
    TUNING_SPLITS,
    Target,
    TrialSeededSampler,
    fail_stale_trials,
    journal_path,
    open_study,
    plan_study,
)
from lar_cli.app.tune.trials import run_one_trial, train_trial, validation_accuracy, work
from lar_cli.app.tune.tuned import config_provenance, mark_untuned, tuned_config

__all__ = [
    "JOURNAL",
    "SAMPLERS",
    "STUDY_SETTINGS",
    "TUNING_SPLITS",
    "SearchSpace",
    "Target",
    "TrialSeededSampler",
    "TuneOptions",
    "TuneResult",
    "best_config",
    "build_space",
    "config_provenance",
    "declared_space",
    "fail_stale_trials",
    "find_studies",
    "journal_path",
    "mark_untuned",
    "open_study",
    "plan_study",
    "read_best",
    "read_space_file",
    "run_one_trial",
    "study_settings",
    "summary_table",
    "train_trial",
    "tune",
    "tuned_config",
    "validation_accuracy",
    "work",
    "write_outputs",
]
