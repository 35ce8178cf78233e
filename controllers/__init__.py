"""Pinpoint controllers: the fuel-optimal expert, the trajectory campaign,
the neural policy and the policy as a Drake controller system."""
