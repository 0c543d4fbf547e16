"""The command line's commands, one module per group (`chorus data|model|sim|train|serve|rollout|experiment|
eval|demo`): the top layer, which may use every package below it; ``chorus.cli`` puts them together."""
