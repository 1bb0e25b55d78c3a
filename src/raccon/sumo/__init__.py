"""RACCON inside SUMO traffic: a SUMO scenario drives the leader, raccon's string follows it
and is shown back in SUMO, where the traffic behind reacts to it (``raccon sumo``; the
``sumo`` extra: eclipse-sumo and libsumo). See :mod:`raccon.sumo.cosim`."""
