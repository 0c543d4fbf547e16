"""Robot runtimes over the simulated team: decentralized rollouts through the policy server."""
