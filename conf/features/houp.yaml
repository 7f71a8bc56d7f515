# HOUP, Histogram of Oriented Uniform Patterns (Fazl-Ersi & Tsotsos, IJRR 2012): 6 Gabor
# filters (phase 0), uniform LBP (59 bins) of each response, counted in 3x3 blocks
# (3186-D), then PCA per block (70 each, 630-D) scaled to [0, 1] on the reference.
# See mspr_torch/features/houp.py and docs/houp.md.
#
# wavelength / sigma / aspect: the paper chose them by search and does not give them. Ours
# were searched on reference traverses only: GardensPoint day_left <-> day_right (both day
# traverses; no night frame read), HOUP -> this pca -> 1-NN Spearman, R@1 (+-2 frames) and
# AUC averaged over both directions, over wavelength 2..11 px, sigma 0.5..2 px (at most half
# a wavelength), aspect 0.25..1. Best: wavelength 4, sigma 0.75, aspect 0.5 (R@1 0.795, AUC
# 0.736); aspect 0.5 beat 1.0 at every (wavelength, sigma), and sigma >= 2 lost 0.1-0.4 R@1.
name: houp
backbone:
  _target_: mspr_torch.features.houp.HOUP
  image_size: [48, 64]      # (H, W) working size, INTER_AREA (as gist and pixels)
  blocks: [3, 3]            # histogram grid (rows, cols); the paper's best of 1x1..5x5
  orientations: 6           # theta = n pi / 6, n = 0..5
  wavelength: 4.0           # lambda, pixels per cycle (searched, see above)
  sigma: 0.75               # Gaussian envelope along the wave, pixels (searched)
  aspect: 0.5               # gamma: envelope across the wave = sigma / aspect (searched)
  half_size: null           # kernel half width; null = ceil(3 sigma / min(aspect, 1)) = 5
  quantisation_bits: 10     # taps = round(kernel * 2^10): exact integer responses
pca:
  _target_: mspr_torch.features.block_pca.BlockPCA
  blocks: ${..backbone.blocks}
  n_components: 70          # per block (the paper: > 95 % of the variance); needs > 70 reference frames
  variance_fraction: null   # or n_components=null and a fraction reached in every block
  scale_to_unit: true       # [0, 1] on the reference (the paper: worth 10-15 points)
batch_size: 256
