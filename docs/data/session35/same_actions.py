import numpy as np, gymnasium as gym, grasp_gym
from pathlib import Path
from sb3_q2opt import Q2Opt
from sb3_q2opt.ensemble import CriticEnsemble, checkpoint_files, ensemble_of
paths=[p for _,p in checkpoint_files("runs/repro/train/q2r/seed0/q2r/checkpoints",10000)]
models=[Q2Opt.load(p,device="cpu") for p in paths]
old=models[-1]; old.policy.set_acting_critic(CriticEnsemble([m.policy.acting_critic for m in models]))
new=Q2Opt.load("runs/s35/q2r_s0_ens.zip",device="cpu")
env=gym.make("BinGrasp-v1",image_size=64,object_split="test",obs_mode="rgb_wrist_proprio")
diff=0
for s in range(10):
    obs,_=env.reset(seed=s)
    for t in range(5):
        a=old.predict(obs,deterministic=True)[0]; b=new.predict(obs,deterministic=True)[0]
        d=np.abs(a-b).max(); diff=max(diff,d)
        obs,*_=env.step(a)
print("max diff",diff)
