# The camera-augmented control: lambda 0, both branches still supervised (paper Sec. V-C). An overlay on the
# method:  scvc fit --config configs/method.yaml --config configs/arms/control.yaml
model:
  lambda_cv: 0.0
