"""The online stage of :meth:`semvps.api.Localizer.localize`, one module a stage, each a
plain function with a typed result:

1. *plan* (:mod:`.plan`): the prior -> the search region -> the candidate poses;
2. *search* (:mod:`.search`): the cascade over the candidates, ranked by the log posterior;
3. *refine* (:mod:`.basins`): the search's distinct basins refined below the grid, the pick;
4. *judge* (:mod:`.judge`): the posterior, the picked pose's accuracy and the status.

Their inputs are :class:`.config.Prior` and :class:`.config.Config`; the prior's density
(GNSS x compass, heavy-tailed) is :mod:`.prior_density`.  Nothing is imported here: import
the stage modules.
"""
