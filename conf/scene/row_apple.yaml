# A hedgerow of apple trees walked on both sides (cameras=row_walk): the apple preset's tree, narrower across the
# row, crowns interleaving (spacing below the crown's width). fruit.count is the mean per tree; the tree count is
# row.trees. Unset fields: the apple preset and SceneParams.
defaults:
  - apple
  - _self_

fruit:
  count: 113
tree:
  crown_radii: [0.98, 0.72, 1.0]
leaves:
  count: 7000
distractors:
  neighbour: false  # the neighbouring rows stand in for it
row:
  trees: 6
  spacing: 1.67
