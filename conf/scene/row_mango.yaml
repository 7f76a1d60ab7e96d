# A hedgerow of mango trees walked on both sides (cameras=row_walk): the mango preset's tree, narrower across the
# row, crowns interleaving (spacing below the crown's width). fruit.count is the mean per tree; the tree count is
# row.trees. Unset fields: the mango preset and SceneParams.
defaults:
  - mango
  - _self_

fruit:
  count: 460
tree:
  crown_radii: [1.65, 1.21, 1.7]
leaves:
  count: 9000
distractors:
  neighbour: false  # the neighbouring rows stand in for it
row:
  trees: 6
  spacing: 2.8
