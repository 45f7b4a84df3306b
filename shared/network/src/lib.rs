//! The planner's ε-network: faer forward, safetensors weights, trainer
