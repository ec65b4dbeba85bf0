"""The gymnasium face: `CounterfactualEnv`, registered as `"m2i_sim/Counterfactual-v0"` by `import m2i_sim`."""
