"""SLAM room: frontend tracking, GTSAM backend, evo evaluation. Never imports torch."""
