# The paper's arm learning rate (Sec. VI-A: 10,000 steps at effective batch 720, learning rate 5e-5, EMA) as an
# overlay on configs/method.yaml, whose 3e-4 trains a policy from scratch in minutes. Nothing else changes.
#   scvc fit --config configs/method.yaml --config configs/recipes/paper_lr.yaml
model:
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 0.00005
      weight_decay: 0.01
