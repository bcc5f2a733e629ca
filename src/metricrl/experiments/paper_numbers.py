"""Numbers the paper published (transcribed from reference-facts.md §14), as data.

Used by the report to put a "paper" column next to a reproduction."""

from __future__ import annotations

METHODS = ['sac', 'deepmdp', 'dbc', 'dbc-normed', 'mico', 'rap', 'simsr']

#: tab:5.2ln (§14.1): reward without LayerNorm (R), as (mean, 95% CI half-width), per task then method.
#: The paper does not state which IID-Gaussian state setting; treat as indicative.
LN_TABLE_R: dict[str, dict[str, tuple[float, float]]] = {
    "cartpole/balance": {"sac": (967.5, 12.3), "deepmdp": (928.7, 32.3), "dbc": (814.1, 86.6), "dbc-normed": (973.7, 12.4), "mico": (966.6, 9.2), "rap": (950.3, 71.2), "simsr": (999.5, 0.5)},
    "finger/turn_easy": {"sac": (592.9, 176.6), "deepmdp": (327.3, 88.5), "dbc": (201.9, 38.5), "dbc-normed": (619.0, 35.1), "mico": (419.0, 75.9), "rap": (240.6, 36.4), "simsr": (926.8, 10.9)},
    "walker/run": {"sac": (635.3, 19.8), "deepmdp": (347.8, 84.0), "dbc": (23.9, 2.6), "dbc-normed": (628.9, 25.7), "mico": (455.9, 41.3), "rap": (649.4, 11.1), "simsr": (760.6, 19.4)},
    "quadruped/run": {"sac": (233.8, 59.0), "deepmdp": (381.1, 64.9), "dbc": (219.5, 63.5), "dbc-normed": (433.3, 47.3), "mico": (417.9, 44.2), "rap": (441.1, 93.7), "simsr": (847.4, 21.7)},
    "finger/turn_hard": {"sac": (177.6, 66.1), "deepmdp": (168.3, 50.4), "dbc": (97.9, 11.8), "dbc-normed": (414.7, 49.5), "mico": (207.2, 53.8), "rap": (110.8, 17.0), "simsr": (885.4, 24.5)},
    "hopper/hop": {"sac": (0.1, 0.0), "deepmdp": (31.3, 16.7), "dbc": (0.3, 0.3), "dbc-normed": (51.1, 13.4), "mico": (0.4, 0.3), "rap": (0.8, 0.5), "simsr": (233.9, 22.6)},
}
#: tab:5.2ln (§14.1): reward with LayerNorm on the encoder output (R'); SimSR: L2 norm then LN.
LN_TABLE_R_LN: dict[str, dict[str, tuple[float, float]]] = {
    "cartpole/balance": {"sac": (979.5, 20.1), "deepmdp": (994.6, 3.6), "dbc": (943.6, 24.1), "dbc-normed": (975.5, 19.9), "mico": (936.1, 29.8), "rap": (981.7, 19.1), "simsr": (980.2, 19.3)},
    "finger/turn_easy": {"sac": (770.6, 65.8), "deepmdp": (955.0, 7.1), "dbc": (193.7, 22.2), "dbc-normed": (577.5, 33.7), "mico": (745.3, 47.6), "rap": (412.8, 39.3), "simsr": (934.6, 16.0)},
    "walker/run": {"sac": (534.5, 53.6), "deepmdp": (776.0, 5.9), "dbc": (342.9, 54.5), "dbc-normed": (759.8, 19.4), "mico": (611.0, 22.5), "rap": (661.6, 88.4), "simsr": (761.6, 20.0)},
    "quadruped/run": {"sac": (483.8, 6.0), "deepmdp": (891.1, 17.8), "dbc": (291.3, 55.0), "dbc-normed": (509.5, 35.4), "mico": (467.4, 21.8), "rap": (687.3, 59.8), "simsr": (832.9, 63.4)},
    "finger/turn_hard": {"sac": (495.7, 53.1), "deepmdp": (925.8, 14.7), "dbc": (95.9, 12.4), "dbc-normed": (473.4, 39.9), "mico": (335.1, 42.6), "rap": (201.1, 26.3), "simsr": (917.1, 13.9)},
    "hopper/hop": {"sac": (12.4, 4.9), "deepmdp": (195.4, 19.9), "dbc": (6.2, 4.8), "dbc-normed": (125.8, 22.3), "mico": (1.8, 2.0), "rap": (1.0, 0.3), "simsr": (207.4, 36.4)},
}

#: tab:state_levels (§14.2): per-task Avg (over the §5.1 IID-Gaussian settings and 7 methods), best (Max)
#: and worst (Min) method average over 12 runs, Max/Min, difficulty level.
STATE_LEVELS: dict[str, dict] = {
    "ball_in_cup/catch": {'avg': 934.8, 'max': 977.4, 'min': 841.7, 'ratio': 1.2, 'level': 'Easy'},
    "cartpole/balance": {'avg': 919.4, 'max': 997.3, 'min': 791.2, 'ratio': 1.3, 'level': 'Easy'},
    "cartpole/balance_sparse": {'avg': 877.7, 'max': 983.6, 'min': 772.3, 'ratio': 1.3, 'level': 'Easy'},
    "walker/stand": {'avg': 834.6, 'max': 979.0, 'min': 437.8, 'ratio': 2.2, 'level': 'Easy'},
    "cartpole/swingup": {'avg': 818.1, 'max': 874.1, 'min': 707.6, 'ratio': 1.2, 'level': 'Easy'},
    "walker/walk": {'avg': 805.7, 'max': 961.9, 'min': 382.4, 'ratio': 2.5, 'level': 'Easy'},
    "reacher/easy": {'avg': 740.1, 'max': 955.1, 'min': 453.0, 'ratio': 2.1, 'level': 'Medium'},
    "finger/spin": {'avg': 728.8, 'max': 923.6, 'min': 498.5, 'ratio': 1.9, 'level': 'Medium'},
    "quadruped/walk": {'avg': 703.1, 'max': 948.9, 'min': 245.5, 'ratio': 3.9, 'level': 'Medium'},
    "cartpole/swingup_sparse": {'avg': 647.3, 'max': 839.1, 'min': 531.9, 'ratio': 1.6, 'level': 'Medium'},
    "reacher/hard": {'avg': 641.1, 'max': 853.0, 'min': 340.3, 'ratio': 2.5, 'level': 'Medium'},
    "finger/turn_easy": {'avg': 587.8, 'max': 926.5, 'min': 207.7, 'ratio': 4.5, 'level': 'Medium'},
    "walker/run": {'avg': 545.8, 'max': 776.1, 'min': 117.4, 'ratio': 6.6, 'level': 'Medium'},
    "cheetah/run": {'avg': 533.4, 'max': 859.0, 'min': 129.8, 'ratio': 6.6, 'level': 'Medium'},
    "pendulum/swingup": {'avg': 514.3, 'max': 824.5, 'min': 247.2, 'ratio': 3.3, 'level': 'Medium'},
    "quadruped/run": {'avg': 460.7, 'max': 864.3, 'min': 199.0, 'ratio': 4.3, 'level': 'Hard'},
    "finger/turn_hard": {'avg': 435.6, 'max': 893.0, 'min': 102.6, 'ratio': 8.7, 'level': 'Hard'},
    "hopper/stand": {'avg': 261.9, 'max': 878.4, 'min': 22.3, 'ratio': 39.3, 'level': 'Hard'},
    "acrobot/swingup": {'avg': 75.7, 'max': 246.1, 'min': 11.2, 'ratio': 22.0, 'level': 'Hard'},
    "hopper/hop": {'avg': 64.7, 'max': 243.4, 'min': 1.5, 'ratio': 162.4, 'level': 'Hard'},
}
#: tab:pixel_levels (§14.3): the same over clean, gray/colour video, gray/colour image and noise
#: backgrounds, 5 runs.
PIXEL_LEVELS: dict[str, dict] = {
    "cartpole/balance": {'avg': 949.3, 'max': 986.7, 'min': 905.5, 'ratio': 1.1, 'level': 'Easy'},
    "cartpole/balance_sparse": {'avg': 915.3, 'max': 999.4, 'min': 804.6, 'ratio': 1.2, 'level': 'Easy'},
    "walker/stand": {'avg': 887.7, 'max': 959.1, 'min': 633.7, 'ratio': 1.5, 'level': 'Easy'},
    "finger/spin": {'avg': 815.2, 'max': 909.5, 'min': 426.4, 'ratio': 2.1, 'level': 'Easy'},
    "cartpole/swingup": {'avg': 765.0, 'max': 853.2, 'min': 551.1, 'ratio': 1.5, 'level': 'Medium'},
    "ball_in_cup/catch": {'avg': 719.2, 'max': 887.8, 'min': 263.4, 'ratio': 3.4, 'level': 'Medium'},
    "walker/walk": {'avg': 718.9, 'max': 909.1, 'min': 360.8, 'ratio': 2.5, 'level': 'Medium'},
    "point_mass/easy": {'avg': 421.5, 'max': 558.6, 'min': 256.1, 'ratio': 2.2, 'level': 'Medium'},
    "cartpole/swingup_sparse": {'avg': 409.6, 'max': 680.4, 'min': 57.8, 'ratio': 11.8, 'level': 'Medium'},
    "reacher/easy": {'avg': 336.8, 'max': 949.1, 'min': 113.0, 'ratio': 8.4, 'level': 'Hard'},
    "pendulum/swingup": {'avg': 313.2, 'max': 468.9, 'min': 9.3, 'ratio': 50.5, 'level': 'Hard'},
    "cheetah/run": {'avg': 299.4, 'max': 411.0, 'min': 144.7, 'ratio': 2.8, 'level': 'Hard'},
    "walker/run": {'avg': 285.5, 'max': 441.9, 'min': 77.3, 'ratio': 5.7, 'level': 'Hard'},
    "hopper/hop": {'avg': 73.6, 'max': 122.5, 'min': 5.6, 'ratio': 22.0, 'level': 'Hard'},
}

#: tab:model_update_time (§14.4): model-update time as a multiple of SAC (NVIDIA L40S, walker/walk,
#: S = R^24, Xi = R^32).
UPDATE_TIME_RATIO: dict[str, dict[str, float]] = {
    "pixels": {"sac": 1.0, "deepmdp": 1.44, "dbc": 2.03, "dbc-normed": 2.12, "mico": 1.53, "rap": 2.2, "simsr": 1.75},
    "state": {"sac": 1.0, "deepmdp": 1.42, "dbc": 1.76, "dbc-normed": 1.95, "mico": 1.39, "rap": 2.08, "simsr": 1.68},
}

#: §14.7: protocol numbers.
SEEDS = {"state": 12, "pixels": 5}
REPORT_WINDOW = (1_950_000, 2_050_000)
DEFAULT_BUDGET = 2_500_000

METHOD_LABELS = {"sac": "SAC", "deepmdp": "DeepMDP", "dbc": "DBC", "dbc-normed": "DBC-normed", "mico": "MICo",
                 "rap": "RAP", "simsr": "SimSR"}


def ln_paper(task: str, method: str, with_ln: bool) -> tuple[float, float] | None:
    """The paper's (mean, CI) for ``method`` (a base name, e.g. "dbc-normed") on ``task``, or None."""
    table = LN_TABLE_R_LN if with_ln else LN_TABLE_R
    return table.get(task, {}).get(method)


def task_level(task: str, obs: str) -> dict | None:
    return (PIXEL_LEVELS if obs == "pixels" else STATE_LEVELS).get(task)


def task_rank(task: str, obs: str) -> tuple:
    """Sort key of the paper's task order (tab:state_levels / tab:pixel_levels: easy to hard, by the average
    return), which its per-task tables and figures follow; tasks the paper has no level for come after, by name."""
    levels = PIXEL_LEVELS if obs == "pixels" else STATE_LEVELS
    order = {t: i for i, t in enumerate(levels)}
    return (order.get(task, len(order)), task)
