"""Evaluation on top of everything: the methods (how each trains, is served and deployed), the protocol
(paired scenes, seeds, statistics, cell keys, each question's goals), the experiment harness, the
reports, and the probes behind `chorus eval`."""
