"""Model protocol, composable parts, specs, tabular and linear-Gaussian models."""
from pomdpjax.models.agent import Agent, Environment, Problem
from pomdpjax.models.base import (POMDP, BlackboxPOMDP, ComposedPOMDP, InitialStateModel,
                                  ObservationModel, PolicyModel, RewardModel, Step,
                                  TransitionModel, check_action)
from pomdpjax.models.gaussian import LinearGaussianPOMDP, mvn_log_prob
from pomdpjax.models.protocol import check_observation
from pomdpjax.models.sparse import (SparseTabularPOMDP, sparse_tabular_pomdp, tabulate_sparse,
                                    to_sparse)
from pomdpjax.models.specs import (Box, Discrete, check_compatible, get_action_spec,
                                   get_observation_spec, require_discrete)
from pomdpjax.models.tabular import TabularPOMDP, tabular_pomdp, tabulate

__all__ = ["Agent", "Environment", "Problem", "POMDP", "BlackboxPOMDP", "ComposedPOMDP",
           "InitialStateModel", "ObservationModel", "PolicyModel", "RewardModel", "Step",
           "TransitionModel", "check_action", "check_observation", "LinearGaussianPOMDP",
           "mvn_log_prob", "TabularPOMDP", "tabular_pomdp", "tabulate", "SparseTabularPOMDP",
           "sparse_tabular_pomdp", "tabulate_sparse", "to_sparse", "Box", "Discrete", "check_compatible",
           "get_action_spec", "get_observation_spec", "require_discrete"]
