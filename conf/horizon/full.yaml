# @package planner
horizon: full
