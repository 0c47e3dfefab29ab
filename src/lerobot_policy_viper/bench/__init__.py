"""`viper-bench`: Viper against LeRobot's ACT and Diffusion Policy on the task suite (grid, runner,
statistics, timing, report)."""
