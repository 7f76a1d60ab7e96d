# A hedgerow of pear trees walked on both sides (cameras=row_walk): the pear preset's tree, narrower across the
# row, crowns interleaving (spacing below the crown's width). fruit.count is the mean per tree; the tree count is
# row.trees. Unset fields: the pear preset and SceneParams.
defaults:
  - pear
  - _self_

fruit:
  count: 100
tree:
  crown_radii: [0.9, 0.66, 1.3]
leaves:
  count: 6500
distractors:
  neighbour: false  # the neighbouring rows stand in for it
row:
  trees: 6
  spacing: 1.53
