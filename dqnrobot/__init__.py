"""dqnrobot."""
