# A hedgerow of lemon trees walked on both sides (cameras=row_walk): the lemon preset's tree, narrower across the
# row, crowns interleaving (spacing below the crown's width). fruit.count is the mean per tree; the tree count is
# row.trees. Unset fields: the lemon preset and SceneParams.
defaults:
  - lemon
  - _self_

fruit:
  count: 130
tree:
  crown_radii: [1.05, 0.77, 1.2]
leaves:
  count: 8000
distractors:
  neighbour: false  # the neighbouring rows stand in for it
row:
  trees: 6
  spacing: 1.78
