"""The box-stacking task: symbolic states and actions, pymunk physics, headless rendering,
and a Gymnasium environment. Knows nothing of learning."""
