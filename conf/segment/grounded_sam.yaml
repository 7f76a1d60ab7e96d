# Grounding DINO + SAM (pip install 'fruitsplat[sam]'). Checkpoints are read from local folders in the
# transformers format; nothing is downloaded at run time. Put them in $FRUITSPLAT_MODELS (default
# ~/.cache/fruitsplat/models), e.g. once, on a machine with internet:
#   huggingface-cli download IDEA-Research/grounding-dino-base --local-dir $FRUITSPLAT_MODELS/grounding-dino-base
#   huggingface-cli download facebook/sam-vit-base --local-dir $FRUITSPLAT_MODELS/sam-vit-base
# Every key and its default: GroundedSamSegmentConfig (fruitsplat/segment/config.py); this file lists only what differs.
defaults:
  - grounded_sam_schema

name: grounded_sam
dino: ${oc.env:FRUITSPLAT_MODELS,'~/.cache/fruitsplat/models'}/grounding-dino-base
sam: ${oc.env:FRUITSPLAT_MODELS,'~/.cache/fruitsplat/models'}/sam-vit-base
