"""The monitor's parameters: windows, thresholds and limits (the paper's Scenario 1/2 protocol by default)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from pipeline.checks import check_fields
from pipeline.errors import ConfigError

#: the range of ``false_alarm_steps``: below 10 steps an alarm is noise; above 1e12 the threshold is beyond
#: what any log can show
MIN_FALSE_ALARM_STEPS = 10.0
MAX_FALSE_ALARM_STEPS = 1e12


@dataclass(frozen=True)
class MonitorParams:
    """Windows, thresholds and limits of the monitor (the paper's Scenario 1/2 protocol by default)."""

    d_train: int = 30  # training samples of a new local model
    d_test: int = 15  # out-of-sample errors in a model's window; steps without a valid tree before the rule fires
    min_test: int = 5  # errors a window needs before its verdict counts
    theta_t: float = 0.150  # metres, mean translational error of a valid model
    theta_r_deg: float = 45.0  # degrees, mean rotational error of a valid model
    max_complexity: int = 2  # actions of a new candidate (and of the schema learned from scratch)
    recovered_hold: int = 5  # consecutive valid steps that make a recovery
    learn_steps: int = 100  # from scratch: steps buffered before the initial schema is learned
    speculate: bool = False  # train replacement candidates as soon as an edge turns invalid
    recall_window: int = 5  # latest errors a history model is judged on to be recalled (d_test: the whole window)
    #: from scratch: thresholds = 3 sigma estimated while learning (as `fit --theta auto`), sqrt(2) wider for
    #: an edge between two observed parts
    theta_auto: bool = False
    trim: float = 0.0  # fraction of a window's largest errors left out of its mean (0: the paper's mean)
    refine_to: int = 0  # > d_train: a new model keeps learning while valid in the tree, up to this many samples
    refine_every: int = 5  # refit a refining model every this many added samples
    #: the kinds of local models: "auto" (the schema learned from scratch chooses among joint models and
    #: GPs; new candidates during a repair are joint models, which need fewer samples), or "gp" (the
    #: paper's Gaussian processes throughout)
    model_kinds: str = "auto"
    #: the test of a tree edge: "cusum" (a sequential test of the whitened residuals, `pipeline.monitor.
    #: sequential`: an alarm as soon as the evidence suffices) or "window" (the paper's window mean against
    #: theta_t / theta_r, and d_test steps without a valid tree before the rule fires)
    test: str = "cusum"
    false_alarm_steps: float = 1e5  # cusum: mean steps between false alarms per edge (sets its threshold)
    cusum_shift: float = 2.0  # cusum: residual scale, in units of the noise, the statistic is tuned to detect
    #: cusum: a remembered model replaces the tree edge of its pair as soon as the log-likelihood ratio of
    #: its residuals against the edge's reaches the test's threshold (a repair or a repeated fault recalled
    #: before the edge's own alarm); False: remembered models are recalled only for an edge that alarmed
    switch: bool = True
    min_alarm_steps: int = 3  # cusum: steps of evidence an alarm needs at least (no single wild observation alarms)
    #: cusum: per-axis noise of one observation; None: from the data (extract's per-pose uncertainty, at
    #: least the noise estimated while learning, or theta / 3 given a schema)
    noise_t_mm: float | None = None
    noise_r_deg: float | None = None

    def __post_init__(self) -> None:
        check_fields(self, "detect parameter")
        for name in ("d_train", "d_test", "min_test", "recovered_hold"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"monitor parameter {name} must be >= 1, got {getattr(self, name)}")
        if self.d_train < 2:
            raise ConfigError(f"monitor parameter d_train must be >= 2 (a GP needs two rows), got {self.d_train}")
        if self.min_test > self.d_test:
            raise ConfigError(f"min_test ({self.min_test}) must not exceed d_test ({self.d_test})")
        if not (math.isfinite(self.theta_t) and self.theta_t > 0 and math.isfinite(self.theta_r_deg)
                and self.theta_r_deg > 0):
            raise ConfigError("monitor thresholds theta_t and theta_r_deg must be positive")
        if not 0.0 <= self.trim < 0.5:
            raise ConfigError(f"trim must be a fraction in [0, 0.5), got {self.trim}")
        if not 1 <= self.recall_window <= self.d_test:
            raise ConfigError(f"recall_window must be between 1 and d_test ({self.d_test}), got {self.recall_window}")
        if self.max_complexity < 0:
            raise ConfigError(f"max_complexity must be >= 0, got {self.max_complexity}")
        if self.refine_to and self.refine_to <= self.d_train:
            raise ConfigError(f"refine_to must be 0 (off) or above d_train ({self.d_train}), got {self.refine_to}")
        if self.refine_every < 1:
            raise ConfigError(f"refine_every must be >= 1, got {self.refine_every}")
        if self.model_kinds not in ("auto", "gp"):
            raise ConfigError(f"model_kinds must be auto or gp, got {self.model_kinds!r}")
        if self.test not in ("cusum", "window"):
            raise ConfigError(f"test must be cusum or window, got {self.test!r}")
        if not (isinstance(self.false_alarm_steps, (int, float)) and math.isfinite(self.false_alarm_steps)
                and MIN_FALSE_ALARM_STEPS <= self.false_alarm_steps <= MAX_FALSE_ALARM_STEPS):
            raise ConfigError(f"false_alarm_steps (mean steps between false alarms per edge) must be between "
                              f"{MIN_FALSE_ALARM_STEPS:g} and {MAX_FALSE_ALARM_STEPS:g}, got {self.false_alarm_steps!r}")
        if not (math.isfinite(self.cusum_shift) and self.cusum_shift > 1.0):
            raise ConfigError(f"cusum_shift must be above 1 (a residual scale larger than the noise), "
                              f"got {self.cusum_shift!r}")
        if self.min_alarm_steps < 1:
            raise ConfigError(f"min_alarm_steps must be >= 1, got {self.min_alarm_steps}")
        for name in ("noise_t_mm", "noise_r_deg"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive noise (per axis of one observation) or null to "
                                  f"take it from the data, got {value!r}")
        if self.learn_steps < 10:
            raise ConfigError(f"learn_steps must be >= 10 to learn a schema, got {self.learn_steps}")

    @property
    def theta_r(self) -> float:
        """Rotational threshold in radians."""
        return math.radians(self.theta_r_deg)

    @property
    def rule_steps(self) -> int:
        """Steps without a valid tree before the detection rule fires: d_test for the window test, one
        for the sequential test (its alarm is already the evidence)."""
        return 1 if self.test == "cusum" else self.d_test
