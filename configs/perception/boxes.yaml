# PolicyNet training (perception/nn/train.py) on the AiNSTEC "boxes" set: the seen blocks
# only, one camera only (the paper's protocol; other cameras are for transfer tests).
# Reproduce models/boxes/policy.pt (`make model` runs these three):
#   cell dataset generate --camera ainstec_pro_l_200 --scenes 400 --seed 0 --out data/boxes/train
#   cell dataset generate --camera ainstec_pro_l_200 --scenes 40 --seed 100000 --out data/boxes/val
#   cell train --config configs/perception/boxes.yaml [--resume]
# Relative paths are relative to the working directory (run from the repository root).
data:
  train_dir: data/boxes/train   # cdrgp-boxes-v1 sets (docs/PERCEPTION_CONTRACTS.md),
  val_dir: data/boxes/val       # generated with disjoint seeds (training refuses overlaps)
  classes: [background, block_25x25x25, block_50x25x25, block_75x25x25, block_50x50x25,
            block_50x25x50]
model:
  widths: [16, 32, 48, 64]      # UNet levels (stride 1, 2, 4, 8 voxels)
  blocks: 1                     # residual blocks per level and side
  voxel_size_m: 0.005
  backend: torch
augment:
  rotate_z: true                # uniform angle about the vertical through the scene centre
  flip_prob: 0.5                # mirror x (with the rotation: every mirror image)
  scale: 0.05                   # uniform in [0.95, 1.05]; small, the classes are block sizes
  jitter_m: 0.001               # Gaussian σ per point and axis
loss:                           # weights of the PointGroup loss parts
  semantic: 1.0
  offset_l1: 1.0                # L1 in cm over object points
  offset_dir: 1.0
  score: 1.0
score:                          # ScoreNet (S_f of eq. 5) training proposals
  start_step: 1000              # the foreground mask is at ~99 % accuracy by step 500
  cluster_radius_m: 0.0075      # PointGroup ball query, original coordinates
  shift_radius_m: 0.0075        # ... and offset-shifted coordinates p + o
  min_points: 10
  max_proposals: 64             # per scene
train:
  seed: 0
  epochs: 20                    # 4000 steps of batch 2: ~35 min on this 2-core CPU
  batch_scenes: 2
  lr: 0.002                     # AdamW, cosine decay to lr · lr_final_fraction
  lr_final_fraction: 0.05
  weight_decay: 0.0001
  threads: 2
  max_minutes: 45               # wall-clock cap of one invocation; --resume continues
  stop_at_step: null
  log_every: 50
  eval_every: 1000
  val_max_scenes: 20
  checkpoint_every: 500
  keep_checkpoints: 2
  checkpoint_dir: runs/perception/boxes
