"""Pure numpy metrics: motion prediction (WOMD), scene compliance, counterfactual fidelity."""
