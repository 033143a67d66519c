"""AvoidBench-style evaluation of the MAVRL stack (`mavrl bench`): trials, metrics, runners, baselines, statistics, plots."""
