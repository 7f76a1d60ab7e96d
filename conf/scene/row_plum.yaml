# A hedgerow of plum trees walked on both sides (cameras=row_walk): the plum preset's tree, narrower across the
# row, crowns interleaving (spacing below the crown's width). fruit.count is the mean per tree; the tree count is
# row.trees. Unset fields: the plum preset and SceneParams.
defaults:
  - plum
  - _self_

fruit:
  count: 312
tree:
  crown_radii: [0.9, 0.66, 1.0]
leaves:
  count: 7000
distractors:
  neighbour: false  # the neighbouring rows stand in for it
row:
  trees: 6
  spacing: 1.53
