# Table 3's rows without BEV on the synthetic town: the visual stream on the frozen Stage I bottom, as
# vpr_convap.yaml (Table 4 ②). The paper's rows start from an ImageNet trunk, which no machine here has; a
# randomly initialised trunk is Table 4 ①'s row, so each Table 3 Δ measures the structural stream alone.
model:
  share_bottom: true
  train_visual_bottom: false
