# PolicyNet training (perception/nn/train.py) on the AiNSTEC "open" sets: the scenarios 1–6
# mixed (each scene's drawn from its world seed), every realism effect on (library objects
# of the "train" split, 30 % of them large), camera pose jitter; the semantic head
# class-agnostic (background / object), the offset and score heads on every object. One
# camera only, as the boxes model.
# Reproduce models/open/policy.pt (`make model-open` runs these three):
#   cell dataset generate --camera ainstec_pro_l_200 --kind open --realism on --jitter --scenes 640 --seed 10000 --workers 2 --out data/open/train
#   cell dataset generate --camera ainstec_pro_l_200 --kind open --realism on --jitter --scenes 40 --seed 110000 --workers 2 --out data/open/val
#   cell train --config configs/perception/open.yaml [--resume]
# World seeds: 10000+ and 110000+, apart from the whole-cell evaluations' (0–104) and
# cell eval's test seeds (200000+).
data:
  train_dir: data/open/train
  val_dir: data/open/val
  classes: [background, block_25x25x25, block_50x25x25, block_75x25x25, block_50x50x25,
            block_50x25x50]     # the sets' labels (meta.json); the net learns 2 classes
  class_agnostic: true          # every labelled object, seen or unseen, is foreground
model:
  widths: [16, 32, 48, 64]
  blocks: 1
  voxel_size_m: 0.005
  backend: torch
  features: xyz                 # or height: z above the table only (README, "The open-world model")
augment:
  rotate_z: true
  flip_prob: 0.5
  scale: 0.05
  jitter_m: 0.001
  # Against the position cue (README, "The open-world model"): half the scenes cut to a box
  # up to 12 cm smaller on each side, so objects reach the crop's edge, and x, y taken about
  # a point up to 15 cm off the centre, so a larger real pick area is no longer "far out".
  crop_prob: 0.5
  crop_margin_m: 0.12
  centre_shift_m: 0.15
loss:
  semantic: 1.0
  offset_l1: 1.0
  offset_dir: 1.0
  score: 1.0
score:
  start_step: 1000
  cluster_radius_m: 0.0075
  shift_radius_m: 0.0075
  min_points: 10
  max_proposals: 64
train:
  seed: 0
  epochs: 12.5                  # 4000 steps of batch 2 over 640 scenes: ~19 min alone on 2 cores
  batch_scenes: 2
  lr: 0.002
  lr_final_fraction: 0.05
  weight_decay: 0.0001
  threads: 2
  max_minutes: null             # no cap: `make model-open` runs it to the end
  stop_at_step: null
  log_every: 50
  eval_every: 1000
  val_max_scenes: 20
  checkpoint_every: 500
  keep_checkpoints: 2
  checkpoint_dir: runs/perception/open
