from hjgym.reach.neural.config import TrainConfig


def config(step_count=10000):
    return TrainConfig(width=256, depth=3, batch_size=8192, learning_rate=1e-4, lr_half_life=3000, pretrain_steps=200,
                       curriculum_steps=4000, steps=step_count, seed=0, backward_precision="float32", value_scale=99.6,
                       checkpoint_every=250)
