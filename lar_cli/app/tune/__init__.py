"""``lar tune``: a method's hyper-parameters chosen on validation by random search, on Optuna.

The paper chose every method's hyper-parameters "for overall accuracy on a validation set
through iterative search over random combinations" (Bergstra & Bengio 2012). A study here is
one (data file, method, T): each trial draws a config from the method's declared search space
(``option(space=...)`` in :mod:`lar_cli.training.configs`, narrowed or replaced by ``--space``),
trains it through :func:`lar_cli.app.train.train_run` -- the very function ``lar train`` runs --
and scores it by its validation accuracy at T. The test split is never opened: the data file is
opened with train and val only (:data:`~lar_cli.app.tune.study.TUNING_SPLITS`), and so is every
trial's.

Optuna keeps the study (a journal file in the study's folder by default, or a database URL that
workers on several machines share); it is why a rerun continues, why a trial whose worker was
killed is marked failed instead of poisoning the study, and why ``tpe`` is one word away. The
workers are local processes (``--jobs``) or SLURM jobs through submitit (``--launcher slurm``),
both launched by :func:`lar_cli.app.jobs.launch`.

The modules, in the order a study uses them: ``space`` (what is searched), ``study`` (the
Optuna study, its sampler, stale trials), ``trials`` (one trial, a worker's loop), ``outputs``
(trials.csv, trials.png, best.json and the summary), ``command`` (:class:`TuneOptions` and
:func:`tune`), and ``tuned``, the hook through which ``lar reproduce --tuned`` reads the chosen
configs.
"""

from lar_cli.app.tune.command import STUDY_SETTINGS, TuneOptions, TuneResult, study_settings, tune
from lar_cli.app.tune.outputs import read_best, summary_table
from lar_cli.app.tune.space import SearchSpace, build_space, declared_space
from lar_cli.app.tune.study import Target, journal_path
from lar_cli.app.tune.tuned import config_provenance, mark_untuned, tuned_config

__all__ = [
    "STUDY_SETTINGS",
    "SearchSpace",
    "Target",
    "TuneOptions",
    "TuneResult",
    "build_space",
    "config_provenance",
    "declared_space",
    "journal_path",
    "mark_untuned",
    "read_best",
    "study_settings",
    "summary_table",
    "tune",
    "tuned_config",
]
