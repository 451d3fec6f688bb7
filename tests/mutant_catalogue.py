"""Semantic mutants of spf_core: minimal changes a reader of the paper would call a bug.

Each mutant names one file, one exact piece of its text (which must occur exactly once) and what replaces
it, and says in one line what goes wrong. `scripts/mutants.py` applies them one at a time to a copy of the
tree and records which tests fail; `tests/test_mutant_catalogue.py` checks that every one still applies to
the current tree, so the catalogue cannot rot unnoticed.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # relative to the repository root
    old: str
    new: str
    symptom: str

    def apply(self, text: str) -> str:
        """`text` with the mutant applied; ValueError unless `old` occurs exactly once."""
        count = text.count(self.old)
        if count != 1:
            raise ValueError(f"mutant {self.name}: its old text occurs {count} times in {self.file}, not once; "
                             "update the catalogue (tests/mutant_catalogue.py) to the current code")
        return text.replace(self.old, self.new)

    def apply_in(self, root: Path) -> str:
        """Mutate the file under `root` in place; returns its original text (to restore it)."""
        path = root / self.file
        original = path.read_text()
        path.write_text(self.apply(original))
        return original


AUX, FOURIER, SAC, PPO = "spf_core/auxiliary.py", "spf_core/fourier.py", "spf_core/sac.py", "spf_core/ppo.py"
AGENT, BUFFERS, NUMPY_POLICY = "spf_core/agent.py", "spf_core/buffers.py", "spf_core/numpy_policy.py"
SPF_TARGET_CALL = "fourier_td_target(self.signal(batch), next_re, next_im, self.cfg.gamma, self.cfg.L, batch.not_done)"

SPF_TARGET = [
    Mutant("spf-gamma-0.9", AUX, SPF_TARGET_CALL, SPF_TARGET_CALL.replace("self.cfg.gamma", "0.9 * self.cfg.gamma"),
           "the TD target discounts by 0.9 gamma: the prediction is the DTFT of a shorter horizon"),
    Mutant("spf-no-bootstrap", AUX, SPF_TARGET_CALL, SPF_TARGET_CALL.replace("batch.not_done)", "0 * batch.not_done)"),
           "Y = s_{t+1} on every row: the predictor learns the next state only"),
    Mutant("spf-bootstraps-terminals", AUX, SPF_TARGET_CALL,
           SPF_TARGET_CALL.replace("batch.not_done)", "torch.ones_like(batch.not_done))"),
           "the target bootstraps through terminations: a terminal transition predicts states past the end"),
    Mutant("spf-online-target-predictor", AUX, "next_re, next_im = self.target_predictor(z)",
           "next_re, next_im = self.predictor(z)", "the TD target reads the online predictor, not its target copy"),
    Mutant("spf-online-target-encoder", AUX, "z = state_action_features(self.target_encoder, batch.next_obs, a_next)",
           "z = state_action_features(self.encoder, batch.next_obs, a_next)",
           "the TD target reads the online encoder, not its target copy"),
    Mutant("spf-conjugate-gamma", FOURIER, "return gamma * np.cos(w), -gamma * np.sin(w)",
           "return gamma * np.cos(w), gamma * np.sin(w)",
           "Gamma conjugated: the prediction is the spectrum at -w_k (the recovered sequence runs the wrong way)"),
    Mutant("spf-imaginary-sign", FOURIER, "y_im = m * (g_im * next_re + g_re * next_im)",
           "y_im = m * (g_im * next_re - g_re * next_im)", "the complex product's imaginary part has a wrong sign"),
    Mutant("spf-real-sign", FOURIER, "m * (g_re * next_re - g_im * next_im)", "m * (g_re * next_re + g_im * next_im)",
           "the complex product's real part has a wrong sign"),
    Mutant("ema-tau-one", AUX, "tau = self.cfg.tau\n", "tau = 1.0\n",
           "every scheduled EMA copies the online networks into the targets"),
    Mutant("ema-every-update", AUX, "int(self.main_updates) % self.cfg.target_interval != 0",
           "int(self.main_updates) % 1 != 0", "the targets move on every update, not every target_interval"),
    Mutant("ema-during-pretraining", AUX, "if not pretraining:\n", "if True:\n",
           "pre-training moves the targets and advances the main-loop EMA clock"),
    Mutant("ema-skips-predictor", AUX,
           "pairs = [(self.target_encoder, self.encoder), (self.target_predictor, self.predictor)]",
           "pairs = [(self.target_encoder, self.encoder)]", "the target predictor stays at its initial weights"),
    Mutant("ema-skips-projection", AUX, "pairs.append((self.target_projection, self.projection))", "pass",
           "the target projection stays at its initial weights"),
    Mutant("ema-default-tau-one", "spf_core/config.py", "tau: float = Field(0.01,", "tau: float = Field(1.0,",
           "the aux targets' default EMA rate is 1, not the paper's 0.01"),
    Mutant("freqloss-edges-swapped", AUX, "self.raw_distance(y_lo, f_lo) + self.raw_distance(y_hi, f_hi))",
           "self.raw_distance(y_lo, f_hi) + self.raw_distance(y_hi, f_lo))",
           "the lowest rows' targets are compared with the highest rows' predictions and back"),
    Mutant("freqloss-no-high-rows", AUX, "self.raw_distance(y_lo, f_lo) + self.raw_distance(y_hi, f_hi))",
           "self.raw_distance(y_lo, f_lo))", "the highest edge rows are never trained"),
    Mutant("freqloss-edge-width", AUX, "t.split([e, K - 2 * e, e], dim=1)", "t.split([e + 1, K - 2 * e - 1, e], dim=1)",
           "one middle row is compared raw with the low rows instead of projected"),
    Mutant("projection-online-target", AUX, "y_proj = self.target_projection(y.flatten(1))",
           "y_proj = self.projection(y.flatten(1))", "the target's projection is the online one, not its EMA copy"),
    Mutant("projection-no-second-head", AUX, "self.projection2(self.projection(f.flatten(1)))",
           "self.projection(f.flatten(1))",
           "no extra projection on the online side (the paper's guard against collapse)"),
]

OFE = [
    Mutant("ofe-predicts-current-state", AUX, "F.mse_loss(pred, batch.next_obs[:, : self.target_dims])",
           "F.mse_loss(pred, batch.obs[:, : self.target_dims])", "OFENet regresses s_t instead of s_{t+1}"),
    Mutant("ofe-every-dim", AUX,
           "self.target_dims = min(cfg.ofe_target_dims or obs_dim, obs_dim) if cfg.kind == \"ofe\" else obs_dim",
           "self.target_dims = obs_dim", "OFENet predicts the contact forces of Ant and Humanoid too"),
]

SAC_MUTANTS = [
    Mutant("sac-bootstraps-terminals", SAC, "batch.rew + self.cfg.gamma * batch.not_done * q_next",
           "batch.rew + self.cfg.gamma * q_next", "SAC's target bootstraps through terminations"),
    Mutant("sac-gamma-0.9", SAC, "batch.rew + self.cfg.gamma * batch.not_done * q_next",
           "batch.rew + 0.9 * self.cfg.gamma * batch.not_done * q_next", "SAC's target discounts by 0.9 gamma"),
    Mutant("sac-online-critic-target", SAC, "q_next = self.target_critic(", "q_next = self.critic(",
           "SAC's target reads the online critics, not the target critics"),
    Mutant("sac-max-of-twins", SAC, ".min(0).values - alpha * logp_next", ".max(0).values - alpha * logp_next",
           "the target takes the larger twin Q (overestimation)"),
    Mutant("sac-entropy-bonus-sign", SAC, ".min(0).values - alpha * logp_next", ".min(0).values + alpha * logp_next",
           "the soft target penalises entropy instead of rewarding it"),
    Mutant("sac-polyak-tau-one", SAC, "t.lerp_(o, self.cfg.tau)", "t.lerp_(o, 1.0)",
           "the target critics copy the online ones every update"),
    Mutant("sac-polyak-reversed", SAC, "t.lerp_(o, self.cfg.tau)", "t.lerp_(o, 1 - self.cfg.tau)",
           "the target critics move by 1 - tau toward the online ones"),
    Mutant("sac-alpha-loss-sign", SAC, "-(self.log_alpha * (logp + self.target_entropy)).mean()",
           "(self.log_alpha * (logp + self.target_entropy)).mean()",
           "the temperature rises when the entropy is above target"),
    Mutant("sac-target-entropy-sign", SAC, "self.target_entropy = -float(act_dim)",
           "self.target_entropy = float(act_dim)", "the target entropy is +|A|, not -|A|"),
    Mutant("sac-encoder-not-frozen", SAC, "with frozen(encoder):", "with frozen():",
           "the SAC update runs the encoder in train mode with gradients (BatchNorm statistics move)"),
    Mutant("sac-actor-ignores-q-gradient", SAC, "q = self.critic(encoder.state_action(z_s, a)).min(0).values",
           "q = self.critic(encoder.state_action(z_s, a.detach())).min(0).values",
           "the actor's gradient no longer flows through phi_sa and Q to the action"),
]

PPO_MUTANTS = [
    Mutant("ppo-clip-wide", PPO, "ratio.clamp(1 - clip, 1 + clip)", "ratio.clamp(1 - clip, 1 + 2 * clip)",
           "the ratio's upper clip is 1 + 2 eps"),
    Mutant("ppo-ratio-inverted", PPO, "log_ratio = self.actor.log_prob(z_s, act) - logp_old",
           "log_ratio = logp_old - self.actor.log_prob(z_s, act)", "the importance ratio is pi_old / pi"),
    Mutant("ppo-no-advantage-normalisation", PPO, "adv = (adv - adv.mean()) / (adv.std() + 1e-8)", "adv = adv",
           "advantages are not normalised per minibatch"),
    Mutant("ppo-value-loss-unhalved", PPO, "value_loss = 0.5 * (self.value(z_s) - ret)",
           "value_loss = (self.value(z_s) - ret)",
           "the value loss is twice the textbook's"),
    Mutant("gae-lambda-one", BUFFERS, "reverse_discounted_sum(delta, gamma * lam * not_cut)",
           "reverse_discounted_sum(delta, gamma * not_cut)", "GAE ignores lambda (Monte-Carlo advantages)"),
    Mutant("gae-truncation-is-terminal", AGENT, "t[\"rew\"].float(), t[\"terminated\"], cut)",
           "t[\"rew\"].float(), cut, cut)", "a time-limit truncation is not bootstrapped with V(s')"),
    Mutant("gae-leaks-across-truncations", AGENT, "cut = t[\"terminated\"].bool() | t[\"truncated\"].bool()",
           "cut = t[\"terminated\"].bool()", "the lambda-recursion runs across a truncation into the next episode"),
    Mutant("ppo-log-prob-of-clipped-action", "spf_core/envs.py",
           "out = Step(obs, np.asarray(act, np.float32), float(logp)",
           "out = Step(obs, clip_action(act).astype(np.float32), float(logp)",
           "PPO's ratio compares the log-prob of the clipped action with that of the raw sample"),
]

REPLAY = [
    Mutant("ring-truncation-terminal", BUFFERS, "self.terminated[slots] = terminated",
           "self.terminated[slots] = ended", "a time-limit truncation is stored as a termination (no bootstrap)"),
    Mutant("ring-no-link-across-batches", BUFFERS, "self.next_slot[tail[0]] = slots[0]", "pass",
           "a stream's windows stop at the end of each of its batches"),
    Mutant("ring-steps-restart-every-batch", BUFFERS,
           "(tail[1], tail[2], tail[3]) if tail else (-1, -1, True)", "(-1, -1, True)",
           "episode steps restart at every batch, so windows across batches are cut"),
    Mutant("ring-window-ignores-episode", BUFFERS,
           "valid &= (self.episode_key[cur] == key) & (self.episode_step[cur] == step + j)",
           "valid &= self.episode_step[cur] == step + j",
           "a window follows an overwritten slot into another stream's episode"),
    Mutant("ring-links-across-episodes", BUFFERS, "same = (keys[1:] == keys[:-1]) & ~ended[:-1]",
           "same = np.ones(len(keys) - 1, bool)", "consecutive rows of different episodes are linked"),
]

NUMPY = [
    Mutant("numpy-batchnorm-mean-sign", NUMPY_POLICY, "(b - _array(norm.running_mean)) * scale",
           "(b + _array(norm.running_mean)) * scale", "the actors fold BatchNorm's running mean with the wrong sign"),
    Mutant("numpy-tanh-jacobian-sign", SAC,
           "logp -= (2 * (math.log(2) - u - np.logaddexp(0.0, -2 * u))).sum(-1)",
           "logp += (2 * (math.log(2) - u - np.logaddexp(0.0, -2 * u))).sum(-1)",
           "the actors' squashed log-prob adds the tanh Jacobian instead of subtracting it"),
    Mutant("numpy-gaussian-variance-as-std", PPO, "a = mean + np.exp(log_std) * eps",
           "a = mean + np.exp(2 * log_std) * eps", "PPO actors sample with the variance as the std"),
]

TRAIN_MODE = [
    Mutant("act-restores-policy-flag", AGENT, "        for m in training:\n            m.training = True\n",
           "        module.train(bool(training))\n",
           "acting puts the Policy's flag back on the shared encoder (the train-mode trap)"),
]

TD3 = "spf_core/td3.py"
TD3_MUTANTS = [
    Mutant("td3-target-from-online-critic", TD3, "q_next = self.target_critic(encoder", "q_next = self.critic(encoder",
           "TD3's target bootstraps from the online critics"),
    Mutant("td3-bootstrap-through-terminations", TD3, "return batch.rew + self.cfg.gamma * batch.not_done * q_next",
           "return batch.rew + self.cfg.gamma * q_next", "TD3's target bootstraps past a termination"),
    Mutant("td3-smoothing-unclipped", TD3, ".clamp(-self.cfg.noise_clip, self.cfg.noise_clip)", "",
           "the target policy's smoothing noise is not clipped"),
    Mutant("td3-no-policy-delay", TD3, "if int(self.critic_updates) % self.cfg.policy_delay == 0:", "if True:",
           "the actor and the targets move on every critic update"),
    Mutant("td3-target-action-from-online-actor", TD3, "a_next, _ = self.target_actor(z_s_next, deterministic=True)",
           "a_next, _ = self.actor(z_s_next, deterministic=True)", "the target's action comes from the online actor"),
    Mutant("td3-actor-on-min-q", TD3, "return -self.critic(encoder.state_action(z_s, a))[0].mean()",
           "return -self.critic(encoder.state_action(z_s, a)).min(0).values.mean()",
           "the actor ascends the smaller Q, not the first critic"),
    Mutant("td3-target-actor-never-moves", TD3,
           "for target, online in ((self.target_actor, self.actor), (self.target_critic, self.critic)):",
           "for target, online in ((self.target_critic, self.critic),):", "the target actor stays at its init"),
    Mutant("td3-exploration-unclipped", TD3, "a = (a + self.noise * torch.randn_like(a)).clamp(-1.0, 1.0)",
           "a = a + self.noise * torch.randn_like(a)", "exploring actions leave the [-1, 1] box"),
]

MUTANTS: list[Mutant] = (SPF_TARGET + OFE + SAC_MUTANTS + PPO_MUTANTS + REPLAY + NUMPY + TRAIN_MODE
                         + TD3_MUTANTS)
