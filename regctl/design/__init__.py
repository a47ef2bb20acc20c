"""Controller synthesis: PID, Smith predictor, coupled-unit LQG, rate-constrained MPC."""
