# The paper-like capture: 100 random views at 512² on the upper hemisphere. FruitNeRF found 40 views at
# 512² enough; at 512² a plum is ~6 px wide, at the default 256² only ~3.
defaults:
  - hemisphere

resolution: 512
