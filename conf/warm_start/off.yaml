# @package planner
warm_start: false
