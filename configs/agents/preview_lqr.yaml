agent: preview_lqr
description: >-
  LQ preview tracker: the infinite-horizon LQR with the score's weights plus the optimal
  feedforward of the reference over the observation's whole preview (2 s by default).
params: {}
safety: {}
