# Grounding DINO + SAM (pip install 'fruitsplat[sam]'). Checkpoints are read from local folders in the
# transformers format; nothing is downloaded at run time. Put them in $FRUITSPLAT_MODELS (default
# ~/.cache/fruitsplat/models), e.g. once, on a machine with internet:
#   huggingface-cli download IDEA-Research/grounding-dino-base --local-dir $FRUITSPLAT_MODELS/grounding-dino-base
#   huggingface-cli download facebook/sam-vit-base --local-dir $FRUITSPLAT_MODELS/sam-vit-base
defaults:
  - grounded_sam_schema

name: grounded_sam
cache: true
dino: ${oc.env:FRUITSPLAT_MODELS,'~/.cache/fruitsplat/models'}/grounding-dino-base
sam: ${oc.env:FRUITSPLAT_MODELS,'~/.cache/fruitsplat/models'}/sam-vit-base
prompt: null          # null: fruit.prompt (a singular noun)
box_threshold: 0.3
text_threshold: 0.25
drop_large: true      # the paper's filter: masks over max_area_fraction of the image are dropped
max_area_fraction: 0.2
max_boxes: 300
device: auto
