"""The experiments the command line runs: scenarios on MuJoCo models, the limiter
comparison and the paper's reproduction. The library layers below never import this."""
