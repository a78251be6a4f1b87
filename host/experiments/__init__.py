"""The paper's experiments (i)–(iii) on the simulated team: runner, metrics, figures."""
