//! Avoiding (D3IL): planar end-effector, constraints, Diffuser-style planner, DPCC/SafeDiffuser/MPD baselines
