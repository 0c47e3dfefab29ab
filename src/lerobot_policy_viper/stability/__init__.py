"""Lyapunov stability analysis of closed-loop Viper rollouts (paper §III-D): stage cost, V_N,
eq. 10 and alpha(n) (`lyapunov`), references from demonstrations (`reference`), perturbed
rollouts (`analysis`), a runtime monitor (`monitor`), Fig. 4 / Fig. 6 plots, `viper-stability`."""
