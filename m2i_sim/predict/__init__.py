"""M2I joint inference: relation -> marginal -> conditional -> sample selector, and the baselines.

    predictor = M2IPredictor.from_checkpoints("checkpoints/")        # relation.pt, marginal.pt, conditional.pt
    joint = predictor.predict_pair(scene)                            # JointPrediction, (K, 2, T_f, 2) scene frame
"""

from m2i_sim.predict.baselines import (ConstantVelocityPredictor, JointBaselinePairPredictor,
                                       MarginalBaselinePredictor)
from m2i_sim.predict.checkpoints import DEFAULT_CHECKPOINT_DIR, feature_config_from_dict
from m2i_sim.predict.m2i import ConditionalQuery, M2IPredictor, MarginalQuery
from m2i_sim.predict.selector import (PAPER_SELECTOR, JointSelection, JointSelector, RelationUse, select_joint,
                                      select_product)
from m2i_sim.predict.types import AgentPrediction, JointPrediction

__all__ = [
    "AgentPrediction", "DEFAULT_CHECKPOINT_DIR", "ConditionalQuery", "ConstantVelocityPredictor",
    "JointBaselinePairPredictor", "JointPrediction", "JointSelection", "JointSelector", "PAPER_SELECTOR",
    "M2IPredictor", "MarginalBaselinePredictor", "MarginalQuery", "RelationUse",
    "feature_config_from_dict", "select_joint", "select_product",
]
