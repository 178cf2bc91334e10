"""Factor families: dynamics, reference, control (bounds, rate, reference), barrier (CBFs).

Each builder returns gtsam factors; custom ones are `gtsam.CustomFactor` whose callbacks set
every requested Jacobian with the right shape (a missing or mis-shaped one crashes the process).
"""
