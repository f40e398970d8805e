"""What the paper's Experiment 2 (§6.2) analyses: one method's trained network, on a course it
never saw. Figs. 11-13, the claims on it (C6, C7) and the studies' Experiment-2 tables read
these."""

#: The method whose network Experiment 2 and Figs. 11–13 analyse (§6.2: "method (d)").
ANALYSED_METHOD = "method-d"
#: The unseen course of Experiment 2 (§6.2, Fig. 10).
TEST_COURSE = "concave"
