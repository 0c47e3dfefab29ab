"""Deployment: Viper served over LeRobot 0.7.1's remote inference (`policy_server`, the
`viper-policy-server` command, and `runner`, needs `lerobot[remote]`), and hardware-free LeRobot
robots (`robots`: the simulated ALOHA tasks and a mock arm with cameras of any sizes) for
`lerobot-record`, `lerobot-rollout` and its remote robot client."""

from .robots import ViperAlohaSim, ViperAlohaSimConfig, ViperMock, ViperMockConfig

__all__ = ["ViperAlohaSim", "ViperAlohaSimConfig", "ViperMock", "ViperMockConfig"]
