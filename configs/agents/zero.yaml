agent: zero
description: Always 0 V (for tests). Unfiltered by default; make("zero", safety={}) filters it.
params: {}
safety: false
