# rl-baselines3-zoo hyper-parameters with rl-roa's recorder and callback:
#   python -m rl_zoo3.train --algo sac --env Pendulum-v1 -conf examples/zoo_pendulum.yml \
#       --tensorboard-log runs --eval-freq -1
Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  env_wrapper:
    - rl_roa.callbacks.TransitionRecorder:
        capacity: 20000
  callback:
    - rl_roa.callbacks.RoACallback:
        eval_freq: 5000
        config:           # rl_roa.GPMGSettings fields
          subdiv: 12      # 2**12 cells over the env's state box
          source: probe
          confidence: 0.95
          certificate_checks: 64
        best_model_save_path: logs/roa_best
