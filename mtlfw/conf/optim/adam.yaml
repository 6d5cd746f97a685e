name: adam
lr: 0.003
weight_decay: 0.0
# OpenPCDet's one-cycle: warm up to lr over the first 40 % of the steps, then anneal (cosine)
# to lr / 10 / 10^4; {name: none} keeps lr constant, {name: step, milestones: [...]} decays it
scheduler: {name: onecycle}
