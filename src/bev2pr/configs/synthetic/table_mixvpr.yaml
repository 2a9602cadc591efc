# MixVPR at the synthetic town's 352×128: its mixers are built for the 4×11 block-16 map (the paper's 704×256
# gives 8×22); 4 output rows as the paper's.
model:
  aggregator_kwargs: {in_h: 4, in_w: 11, out_rows: 4}
