# A hedgerow of peach trees walked on both sides (cameras=row_walk): the peach preset's tree, narrower across the
# row, crowns interleaving (spacing below the crown's width). fruit.count is the mean per tree; the tree count is
# row.trees. Unset fields: the peach preset and SceneParams.
defaults:
  - peach
  - _self_

fruit:
  count: 61
tree:
  crown_radii: [0.9, 0.66, 0.9]
leaves:
  count: 5500
distractors:
  neighbour: false  # the neighbouring rows stand in for it
row:
  trees: 6
  spacing: 1.53
