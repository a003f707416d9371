"""The parameters of the stages a command runs, in a module that imports nothing heavy: a command's
``--help`` and its option checks need only these (`FitParams` for fit, `SelectParams` for select;
detect's are `pipeline.monitor.params.MonitorParams`, light as well). extract's `ExtractParams` too. The stages re-export them."""
from __future__ import annotations

import math
from dataclasses import dataclass

from pipeline.checks import check_fields
from pipeline.errors import ConfigError
from pipeline.io.topics import TOPIC_CAMERA_INFO, TOPIC_COMMAND, TOPIC_IMAGE, TOPIC_OBSERVED

#: the camera's optical frame: the root of every body schema (`pipeline.transforms` re-exports it)
CAMERA_FRAME = "camera_optical"
#: the longest chain a kinematic local model of a subset is (`pipeline.learn.kinematic`); longer
#: chains of a part's joints are `pipeline.learn.kinematic.chain`'s
MAX_CHAIN_JOINTS = 4

KIND_CHOICES = ("auto", "gp", "kinematic")

#: `--theta auto` below these (0.1 mm, 0.01 deg) means observations without noise (the models' own
#: interpolation error is all that is left): no threshold can be estimated from them
MIN_AUTO_THETA_T = 1e-4
MIN_AUTO_THETA_R = math.radians(0.01)
#: a part seen in fewer than this fraction of the steps the median part is seen in is left out of
#: the noise estimate of `--theta auto`
RARE_PART_FRACTION = 0.2


@dataclass(frozen=True)
class FitParams:
    max_complexity: int = 2
    theta_t: float = 0.150  # metres
    theta_r_deg: float = 45.0
    theta_auto: bool = False  # estimate the thresholds as 3 sigma from the data
    test_every: int = 5  # every k-th step is held out
    learn_steps: int | None = None  # learn from the first N steps only (e.g. the healthy block of a log)
    min_samples: int = 4  # training samples a candidate needs to be valid
    excite_threshold: float = 1e-6  # a joint whose command spans less (rad) was never excited
    kinds: str = "auto"  # "gp": the paper's Gaussian processes only; "kinematic": joint models only; "auto": both
    folds: int = 0  # >= 2: select on k-fold held-out errors, then refit the chosen models on every row
    robust: bool = True  # trimmed held-out errors, robust joint fits weighted by the observations' uncertainty
    prefer_simpler: float = 0.1  # a simpler kind wins unless a more complex one is better by this fraction
    #: > 1: a candidate is not valid when one with one more action for the same pair is valid and this
    #: many times better in held-out score (a simpler model must not pass for a joint it misses); 0: off
    dominance: float = 1.5
    #: a pair that more than max_complexity actions move (the motion test) also gets a serial chain
    #: of exactly those actions (`pipeline.learn.kinematic.chain`), up to this many joints; 0: off
    max_chain: int = 12

    def __post_init__(self) -> None:
        check_fields(self, "fit parameter")
        if self.max_complexity < 0:
            raise ConfigError(f"max_complexity must be >= 0, got {self.max_complexity}")
        if not (math.isfinite(self.theta_t) and self.theta_t > 0 and math.isfinite(self.theta_r_deg)
                and self.theta_r_deg > 0):
            raise ConfigError("thresholds theta_t and theta_r_deg must be finite and positive")
        if self.test_every < 2:
            raise ConfigError(f"test_every must be >= 2, got {self.test_every}")
        if self.kinds not in KIND_CHOICES:
            raise ConfigError(f"kinds must be one of {', '.join(KIND_CHOICES)}, got {self.kinds!r}")
        if self.folds == 1 or self.folds < 0:
            raise ConfigError(f"folds must be 0 (hold out every test_every-th step) or at least 2, got {self.folds}")
        if self.max_complexity > MAX_CHAIN_JOINTS and self.kinds == "kinematic":
            raise ConfigError(f"kinematic models are chains of at most {MAX_CHAIN_JOINTS} joints; use "
                              f"--max-complexity {MAX_CHAIN_JOINTS} or less, or --kinds auto (Gaussian processes "
                              "for the larger action subsets)")
        if not 0 <= self.prefer_simpler < 10:
            raise ConfigError(f"prefer_simpler must be a fraction >= 0, got {self.prefer_simpler}")
        if self.dominance and self.dominance <= 1:
            raise ConfigError(f"dominance must be 0 (off) or above 1, got {self.dominance}")
        if self.max_chain < 0:
            raise ConfigError(f"max_chain must be >= 0 (0: no long chains), got {self.max_chain}")

    @property
    def theta_r(self) -> float:
        return math.radians(self.theta_r_deg)


@dataclass(frozen=True)
class SelectParams:
    """Block `select`: the tree's root, the end-effector (None: the part with the most actions) and
    whether to refine the tree's kinematic edges against every observation."""

    root: str = CAMERA_FRAME
    end_effector: str | None = None
    refine: bool = True

    def __post_init__(self) -> None:
        check_fields(self, "select parameter")


#: marker mode's dictionary when none is given (the recorder's)
DEFAULT_DICTIONARY = "DICT_4X4_50"


def parse_joint_names(text: str | None) -> tuple[str, ...] | None:
    """``--joint-names a,b,c`` as a tuple; None for none given."""
    if text is None:
        return None
    names = tuple(n.strip() for n in text.split(","))
    return names


@dataclass(frozen=True)
class ExtractParams:
    image_topic: str = TOPIC_IMAGE
    camera_info_topic: str = TOPIC_CAMERA_INFO
    command_topic: str = TOPIC_COMMAND
    observed_topic: str = TOPIC_OBSERVED
    settle_ms: float = 0.0
    layout_file: str | None = None  # a fiducials.json for logs that carry none
    dictionary: str | None = None  # override the layout's ArUco dictionary (marker mode: DEFAULT_DICTIONARY)
    #: m: every marker id seen is a part of its own, posed in the marker's frame (no layout needed)
    marker_size: float | None = None
    marker_names_file: str | None = None  # marker mode: a YAML of ``id: name`` (or ``id: {name, size}``)
    #: a part found in the log rather than named by a layout (a marker id, a tag id) that is seen in
    #: fewer than this fraction of the steps is left out (and reported): a face seen now and then, or
    #: a misread id, adds a part with too few samples to judge its models by
    min_visibility: float = 0.2
    #: markers found in the log (marker mode, tag detections) that move rigidly together are one
    #: part, their bundle learned from the log (`pipeline.perception.bundles`); False: one marker, one part
    bundles: bool = True
    #: comma-separated joint names of a Float64MultiArray command topic, in the controller's order
    #: (default: the log's /robot_description)
    joint_names: str | None = None
    #: ms from a frame's exposure to its stamp (a driver stamping on arrival); None: estimated from the
    #: log where its commands stream (`pipeline.perception.timing`), 0 where they are held
    camera_latency_ms: float | None = None
    #: ms the camera exposes a frame, if known: a pose's uncertainty grows by the part's motion across
    #: the exposure (``sigma_t_m``), and a pose blurred by more than `max_blur_mm` is dropped
    exposure_ms: float | None = None
    max_blur_mm: float = 10.0

    def __post_init__(self) -> None:
        if self.exposure_ms is not None and not (isinstance(self.exposure_ms, (int, float))
                                                 and math.isfinite(self.exposure_ms) and 0 <= self.exposure_ms <= 1000):
            raise ConfigError(f"--exposure-ms must be a number of milliseconds in [0, 1000], got {self.exposure_ms!r}")
        if not (isinstance(self.max_blur_mm, (int, float)) and math.isfinite(self.max_blur_mm)
                and self.max_blur_mm > 0):
            raise ConfigError(f"--max-blur-mm must be a positive number of millimetres, got {self.max_blur_mm!r}")
        if self.camera_latency_ms is not None and not (isinstance(self.camera_latency_ms, (int, float))
                                                       and math.isfinite(self.camera_latency_ms)
                                                       and 0 <= self.camera_latency_ms <= 1000):
            raise ConfigError(f"--camera-latency-ms must be a number of milliseconds in [0, 1000], got "
                              f"{self.camera_latency_ms!r}")
        if self.joint_names is not None:
            names = parse_joint_names(self.joint_names) or ()
            if not names or any(not n for n in names) or len(set(names)) != len(names):
                raise ConfigError(f"--joint-names must be distinct, comma-separated joint names, got "
                                  f"{self.joint_names!r}")
        if not (isinstance(self.settle_ms, (int, float)) and math.isfinite(self.settle_ms) and self.settle_ms >= 0):
            raise ConfigError(f"--settle-ms must be a finite, non-negative number of milliseconds, got "
                              f"{self.settle_ms!r}")
        if self.marker_size is not None and not (isinstance(self.marker_size, (int, float))
                                                 and math.isfinite(self.marker_size) and self.marker_size > 0):
            raise ConfigError(f"--marker-size must be a positive number of metres, got {self.marker_size!r}")
        if not (isinstance(self.min_visibility, (int, float)) and 0 <= self.min_visibility <= 1):
            raise ConfigError(f"--min-visibility must be a fraction of the steps in [0, 1], got {self.min_visibility!r}")
        if self.marker_names_file is not None and self.marker_size is None:
            raise ConfigError("--marker-names names the parts of marker mode; give --marker-size as well")
        if self.marker_size is not None and self.layout_file is not None:
            raise ConfigError("--marker-size makes every marker a part of its own; do not give --layout as well")
        check_fields(self, "extract parameter")
