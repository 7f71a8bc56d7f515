# Oliva & Torralba Gist, identical to Torralba's LabelMe LMgist (512-D for 4 scales x 8
# orientations x 4x4 blocks), then PCA. See mspr_torch/features/gist.py for every step.
name: gist
backbone:
  _target_: mspr_torch.features.gist.Gist
  image_size: [48, 64]                # (H, W); the papers use 48x64 and 128x40
  orientations_per_scale: [8, 8, 8, 8]  # highest frequency scale first
  number_blocks: 4                    # averaging grid is number_blocks x number_blocks
  fc_prefilt: 4.0                     # whitening / contrast normalisation cut-off
  boundary_extension: 32              # symmetric padding before the Gabor FFT (LMgist: 32)
  constant_image: zeros               # zeros | nan (nan = LMgist's 0/0 on a constant image)
  gray: mean                          # mean (LMgist: mean of channels) | bt601 (luma)
  resize_interpolation: auto          # imresizecrop: auto (area when shrinking) | linear | area
pca:
  _target_: mspr_torch.features.pca.PCA
  n_components: null
  variance_fraction: 0.9
  whiten: false
batch_size: 256
