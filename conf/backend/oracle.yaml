# The pipeline's ceiling on a synthetic dataset: the true surfaces that >= 2 training views see, dense and
# empty elsewhere, fruit probability 1 on fruit. Every value is OracleConfig's default
# (fruitsplat/backends/oracle/config.py); README, "Backends".
defaults:
  - oracle_schema

name: oracle
preset: oracle
seed: ${seed}
