"""HIM-HA trainer: vectorised MuJoCo Aliengo environment, Hybrid Internal Model estimator, PPO."""
