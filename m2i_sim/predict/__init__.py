"""M2I joint inference: relation -> marginal -> conditional -> sample selector, baselines and evaluation.

    predictor = M2IPredictor.from_checkpoints("checkpoints/")        # relation.pt, marginal.pt, conditional.pt
    joint = predictor.predict_pair(scene)                            # JointPrediction, (K, 2, T_f, 2) scene frame
    result = evaluate("data/", "test", predictor)                    # nested dict of the paper's tables
    print(format_tables(result))
"""

from m2i_sim.predict.baselines import (ConstantVelocityPredictor, JointBaselinePairPredictor,
                                       MarginalBaselinePredictor)
from m2i_sim.predict.checkpoints import DEFAULT_CHECKPOINT_DIR, feature_config_from_dict
from m2i_sim.predict.evaluation import evaluate, format_tables, write_json_atomic
from m2i_sim.predict.m2i import ConditionalQuery, M2IPredictor, MarginalQuery
from m2i_sim.predict.selector import JointSelection, select_joint, select_product
from m2i_sim.predict.types import JointPrediction, MarginalPrediction

__all__ = [
    "DEFAULT_CHECKPOINT_DIR", "ConditionalQuery", "ConstantVelocityPredictor", "JointBaselinePairPredictor",
    "JointPrediction", "JointSelection",
    "M2IPredictor", "MarginalBaselinePredictor", "MarginalPrediction", "MarginalQuery", "evaluate",
    "feature_config_from_dict", "format_tables", "select_joint", "select_product", "write_json_atomic",
]
