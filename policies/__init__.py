"""Flocking policies with one interface: ``reset(env)``, then ``act(observations)``."""

from policies.base import FlockingPolicy
from policies.network import IdealNetwork, Message, Network
from policies.nldmpf import NLDMPF, NLDMPFConfig
from policies.olfati_saber import OlfatiSaber, OlfatiSaberConfig
from policies.shield import SafetyShield, ShieldConfig, ShieldedEnv

__all__ = ["FlockingPolicy", "Network", "IdealNetwork", "Message", "NLDMPF", "NLDMPFConfig", "OlfatiSaber",
           "OlfatiSaberConfig", "SafetyShield", "ShieldConfig", "ShieldedEnv"]
