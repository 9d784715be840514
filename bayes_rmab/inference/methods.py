"""How `fit` infers: one small, frozen settings object per method.

``MAP()``, ``VI()`` and ``NUTS()`` hold that method's settings and nothing else, in the style of
NumPyro's kernels and Optax's transformations: a setting another method has (``MAP(num_chains=4)``)
is a ``TypeError``, and the objects are hashable, so they are static arguments of the compiled
programs (two equal settings objects share one compilation).

    br.fit(dataset, method=br.MAP())                            # DF-IRL to convergence (L-BFGS)
    br.fit(dataset, method=br.MAP.seed())                       # the seed paper's 30 epochs of Adam
    br.fit(dataset, method=br.NUTS(num_chains=4, num_warmup=1000))
    br.fit(dataset, method=br.VI(num_steps=5000))
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["MAP", "VI", "NUTS", "METHODS", "Method", "as_method", "settings"]

_OPTIMIZERS = ("lbfgs", "adam")
_GUIDES = ("coupled", "arm_blocks", "normal", "lowrank")


def _check_positive_int(owner, name, value):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{owner}({name}=...) must be a positive integer; got {value!r}")


def _check_positive(owner, name, value, *, optional=True):
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"{owner}({name}=...) must be a positive number{' or None' if optional else ''}; got {value!r}")


@dataclasses.dataclass(frozen=True)
class MAP:
    """The posterior mode (the seed's DF-IRL): a deterministic full-batch optimisation that stops
    when it has converged.

    Parameters
    ----------
    optimizer : ``"lbfgs"`` (default: ``optax.lbfgs`` with a zoom line search, suited to a smooth
        deterministic objective; no step size to tune; after ``warmup_epochs`` of the seed's Adam),
        ``"adam"`` (``optax.adam(learning_rate, b1=0.5)``: the seed's), or any
        ``optax.GradientTransformation`` (pass the same object again to reuse the compiled program)
    learning_rate : Adam's step size (default 0.1); with ``"lbfgs"`` None (the line search chooses)
    max_epochs : most optimiser steps (one full-batch gradient each, plus line-search evaluations)
    warmup_epochs : with ``"lbfgs"``, this many first steps are Adam's (step 0.1, ``b1 = 0.5``; default
        10).  Adam moves every parameter at about the same pace; from the prior median, L-BFGS's
        first steps follow the steepest directions (the group-level sites, which sum over many arms)
        and can settle in a poorer local optimum: on the hierarchical model at N = 10,000 about 900
        nats worse than after the warm-up (``benchmarks/bench_map_convergence.py``).  0: none
    tolerance : stop, converged, when the largest absolute component of the gradient of the loss
        (the negative log joint density, in the unconstrained parameters) is at most this; None: no
        gradient rule
    loss_tolerance : stop, converged, when the last 10 steps changed the loss by at most this relative
        to ``max(|loss|, 1)`` (or by ten rounding errors of the dtype, if that is more): the optimiser
        can make no more progress, as at an optimum on a kink of the parameterisation (the monotone
        model's ``|z|`` at zero increment, where the gradient never vanishes).  None: no such rule

    With both tolerances None the optimisation runs exactly ``max_epochs`` steps (`MAP.seed`).
    """

    optimizer: Any = "lbfgs"
    learning_rate: float | None = None
    max_epochs: int = 1000
    warmup_epochs: int | None = None
    tolerance: float | None = 1e-3
    loss_tolerance: float | None = 1e-10

    def __post_init__(self):
        if isinstance(self.optimizer, str):
            if self.optimizer not in _OPTIMIZERS:
                raise ValueError(f"MAP(optimizer=...) must be one of {_OPTIMIZERS} or an optax transformation; "
                                 f"got {self.optimizer!r}")
            if self.optimizer == "lbfgs" and self.learning_rate is not None:
                raise ValueError("MAP(optimizer='lbfgs') takes no learning_rate: its line search chooses each step")
        elif not callable(getattr(self.optimizer, "update", None)):
            raise ValueError(f"MAP(optimizer=...) must be a name or an optax GradientTransformation; got {self.optimizer!r}")
        _check_positive("MAP", "learning_rate", self.learning_rate)
        _check_positive_int("MAP", "max_epochs", self.max_epochs)
        if self.warmup_epochs is not None:
            if self.optimizer != "lbfgs" and self.warmup_epochs:
                raise ValueError("MAP(warmup_epochs=...) applies to optimizer='lbfgs' (the warm-up is Adam's)")
            if isinstance(self.warmup_epochs, bool) or not isinstance(self.warmup_epochs, int) or self.warmup_epochs < 0:
                raise ValueError(f"MAP(warmup_epochs=...) must be a non-negative integer; got {self.warmup_epochs!r}")
        _check_positive("MAP", "tolerance", self.tolerance)
        _check_positive("MAP", "loss_tolerance", self.loss_tolerance)

    @classmethod
    def seed(cls, max_epochs: int = 30) -> "MAP":
        """The seed paper's DF-IRL: Adam (step 0.1, ``b1 = 0.5``), a fixed number of epochs, no stopping rule."""
        return cls(optimizer="adam", learning_rate=0.1, max_epochs=max_epochs, tolerance=None, loss_tolerance=None)

    @property
    def warmup(self) -> int:
        """The Adam steps before L-BFGS (0 for other optimisers)."""
        if self.optimizer != "lbfgs":
            return 0
        return 10 if self.warmup_epochs is None else self.warmup_epochs

    @property
    def name(self) -> str:
        return "map"


@dataclasses.dataclass(frozen=True)
class VI:
    """Variational inference: ``num_steps`` Adam steps on a one-particle ELBO, then ``num_samples``
    draws from the fitted guide.

    Parameters
    ----------
    num_steps : optimiser steps (the ELBO is checked for a plateau at the end, its noise allowed for)
    learning_rate : Adam's step size (``b1 = 0.9``)
    num_samples : posterior draws from the guide
    guide : ``"arm_blocks"`` (default: each arm's parameters, its transition rows included when they
        are uncertain, jointly Gaussian in the unconstrained space with their own covariance, the
        group-level ones mean-field; `bayes_rmab.inference.guides.AutoArmBlockNormal`, O(N)),
        ``"coupled"`` (the group level one full Gaussian, each arm's block given it Gaussian with a
        mean and scales that move with its own group's values; `~bayes_rmab.inference.guides.AutoArmCoupledNormal`,
        O(N)), ``"normal"`` (mean-field Gaussian, `AutoNormal`) or ``"lowrank"``
        (`AutoLowRankMultivariateNormal`: correlations through a low-rank factor)
    particles : with ``"arm_blocks"`` or ``"coupled"``, more than 1: the objective is each arm's
        importance-weighted bound with this many draws of its block per group-level draw
        (`bayes_rmab.inference.arm_elbo`), so the group level fits the arms' marginal likelihood
        instead of being squeezed where the blocks fit worse; each step costs ``particles`` model
        evaluations.  1: the ELBO
    correction : None (the guide's draws) or ``"importance"`` (with ``"arm_blocks"`` or ``"coupled"``):
        the group-level values drawn from a Laplace approximation of their marginal posterior (the arms
        integrated out by importance sampling over the guide's blocks) and resampled by their importance
        weights, each arm's block resampled given them (`bayes_rmab.inference.group_resample`); the
        weights' Pareto k is judged beside the guide's group-level k (it cannot see the error of the
        guide's conditionals, which limits the correction: README, "And VI?").  Costs about
        ``correction_draws x correction_blocks`` model evaluations.  ``"laplace"``: the same, but each
        arm's block drawn from its own Laplace approximation at each group value (a few Newton steps
        from the guide's conditional mean, `bayes_rmab.inference.arm_laplace`) instead of from the
        guide's conditional; each group value also costs about 50 gradients of the arms' own terms (at
        fixed thresholds: a thirtieth of a model evaluation each at N = 999).  ``"laplace_held"``: each
        arm's Laplace t fitted at the group level's mode (found in a few rounds) and its draws held for
        every group value, so that the group level's estimated marginal is smooth in it
        (`bayes_rmab.inference.arm_laplace.held_terms`; refitted at each value, it was not: README, "And VI?")
    correction_draws, correction_blocks : the correction's group-level proposal draws and block draws per arm
    correction_refit_steps, correction_rounds : ``"coupled"`` only: the rounds of refitting the arms'
        conditionals with the group level drawn from the correction's proposal, and Adam steps in each
        (one model evaluation each; 0 rounds, the default: the guide's conditionals, one Laplace
        approximation; 2 rounds covered less at N = 45: README, "And VI?")
    """

    num_steps: int = 2000
    learning_rate: float = 0.02
    num_samples: int = 500
    guide: str = "arm_blocks"
    particles: int = 1
    correction: str | None = None
    correction_draws: int = 1000
    correction_blocks: int = 8
    correction_refit_steps: int = 500
    correction_rounds: int = 0

    def __post_init__(self):
        _check_positive_int("VI", "num_steps", self.num_steps)
        _check_positive_int("VI", "particles", self.particles)
        _check_positive_int("VI", "correction_draws", self.correction_draws)
        _check_positive_int("VI", "correction_blocks", self.correction_blocks)
        for name in ("correction_refit_steps", "correction_rounds"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"VI({name}=...) must be a non-negative integer; got {value!r}")
        if self.correction not in (None, "importance", "laplace", "laplace_held"):
            raise ValueError("VI(correction=...) must be None, 'importance', 'laplace' or 'laplace_held'; got "
                             f"{self.correction!r}")
        if self.correction is not None and self.guide not in ("coupled", "arm_blocks"):
            raise ValueError(f"VI(correction={self.correction!r}) needs an arm guide ('coupled' or 'arm_blocks'); "
                             f"got guide={self.guide!r}")
        _check_positive("VI", "learning_rate", self.learning_rate, optional=False)
        _check_positive_int("VI", "num_samples", self.num_samples)
        if self.guide not in _GUIDES:
            raise ValueError(f"VI(guide=...) must be one of {_GUIDES}; got {self.guide!r}")

    @property
    def name(self) -> str:
        return "vi"


@dataclasses.dataclass(frozen=True)
class NUTS:
    """NumPyro's No-U-Turn sampler (`bayes_rmab.inference.nuts`): ``num_chains`` x (``num_warmup`` +
    ``num_samples``) draws.

    Parameters
    ----------
    chain_method : ``"parallel"`` (one chain per device), ``"vectorized"`` or ``"sequential"``;
        None: parallel when there are at least ``num_chains`` devices, else vectorised
    target_accept_prob : the step-size adaptation's target acceptance rate
    max_tree_depth : NUTS doubles its trajectory at most this many times (at most 2**depth - 1
        leapfrog steps per draw); numpyro's default
    mass_matrix : the mass matrix adapted in warm-up: ``"groups"`` (default) dense over the
        group-level sites (those without an arm axis: a few dozen coordinates) and diagonal over the
        arms' sites, ``"diagonal"`` or ``"dense"`` (every site)
    """

    num_chains: int = 4
    num_warmup: int = 500
    # 4 x 1,000 draws: at 4 x 500 the largest R-hat over the demo's few hundred parameters sat at
    # 1.011-1.018 on every model (above 1.01) although nothing was wrong; at 4 x 1,000, 1.006-1.009
    num_samples: int = 1000
    chain_method: str | None = None
    target_accept_prob: float = 0.8
    max_tree_depth: int = 10
    # The demo's data identify a group's reward increment times its calls' effect far better than
    # either: a ridge across groups whose whitened variance was 0.008 (the next 0.24), which set the
    # diagonal mass's step size (0.06-0.07, 63 leapfrog steps every draw).  A dense block over the
    # group level follows it: step 0.18-0.20, 31 steps, twice the ESS (README, Limits).
    mass_matrix: str = "groups"

    def __post_init__(self):
        for name in ("num_chains", "num_warmup", "num_samples", "max_tree_depth"):
            _check_positive_int("NUTS", name, getattr(self, name))
        if self.mass_matrix not in ("groups", "diagonal", "dense"):
            raise ValueError(f"NUTS(mass_matrix=...) must be 'groups', 'diagonal' or 'dense'; got {self.mass_matrix!r}")
        if self.chain_method not in (None, "parallel", "vectorized", "sequential"):
            raise ValueError(f"NUTS(chain_method=...) must be 'parallel', 'vectorized', 'sequential' or None; "
                             f"got {self.chain_method!r}")
        if not 0 < self.target_accept_prob < 1:
            raise ValueError(f"NUTS(target_accept_prob=...) must lie in (0, 1); got {self.target_accept_prob!r}")

    @property
    def name(self) -> str:
        return "nuts"


Method = MAP | VI | NUTS
# the one table of methods: name -> settings class (its defaults are the method's defaults)
METHODS = {"map": MAP, "nuts": NUTS, "vi": VI}


def as_method(method) -> MAP | VI | NUTS:
    """A settings object, or ``"map"``/``"nuts"``/``"vi"`` for that method's defaults."""
    if isinstance(method, (MAP, VI, NUTS)):
        return method
    if isinstance(method, str) and method in METHODS:
        return METHODS[method]()
    raise ValueError(f"method must be MAP(...), VI(...), NUTS(...) or one of {tuple(METHODS)}; got {method!r}")


def settings(method: MAP | VI | NUTS) -> dict:
    """The method's settings as JSON-friendly values (a custom optax optimiser is named by its type)."""
    values = dataclasses.asdict(method)
    if not isinstance(values.get("optimizer", ""), str):
        values["optimizer"] = type(method.optimizer).__name__
    return values
