# The forward-model graph of task=hockey_tracked: the one of hockey.
defaults:
  - hockey
  - _self_
