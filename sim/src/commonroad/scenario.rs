//! Reading a CommonRoad scenario file (XML, formats 2018b and 2020a): the lanelet network, the obstacles
//! with their shapes and recorded states, and the planning problem.
//!
//! Only what planning needs is kept. Anything else (traffic signs, intersections, tags) is skipped, and
//! anything this reader cannot represent (set-based predictions, uncertain initial states) is refused
//! by name, so a scenario is never planned from a silently partial reading. Every error names the
//! element's path and line.

use std::collections::HashMap;
use std::fmt;

use roxmltree::{Document, Node};

/// A scenario file that cannot be read, with where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("line {line}: {path}: {message}")]
pub struct ScenarioError {
    pub line: u32,
    /// The element's path from the root, e.g. `commonRoad/planningProblem[1]/initialState/velocity`.
    pub path: String,
    pub message: String,
}

/// A point, m.
pub type Point = [f64; 2];

/// A shape in its owner's frame (obstacles) or the world's (goal regions).
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    Rectangle { length: f64, width: f64, center: Point, orientation: f64 },
    Circle { radius: f64, center: Point },
    Polygon { vertices: Vec<Point> },
}

/// A lane: its two bounds in the direction of travel and its neighbours.
#[derive(Debug, Clone, PartialEq)]
pub struct Lanelet {
    pub id: u64,
    pub left: Vec<Point>,
    pub right: Vec<Point>,
    pub successors: Vec<u64>,
    pub predecessors: Vec<u64>,
    /// The neighbour on the left or right, and whether it runs the same way.
    pub adjacent_left: Option<Adjacent>,
    pub adjacent_right: Option<Adjacent>,
    /// The posted speed limit, m/s: the lanelet's own (2018b) or its maximum-speed sign's (2020a).
    pub speed_limit: Option<f64>,
}

impl Lanelet {
    /// Whether `p` lies on the lane: inside the polygon of its left bound and its right bound backwards.
    pub fn contains(&self, p: Point) -> bool {
        polygon_contains(&outline(&self.left, &self.right), p)
    }
}

/// The polygon between a left and a right bound running the same way.
pub fn outline(left: &[Point], right: &[Point]) -> Vec<Point> {
    left.iter().chain(right.iter().rev()).copied().collect()
}

/// Even-odd point-in-polygon test.
pub fn polygon_contains(polygon: &[Point], p: Point) -> bool {
    let mut inside = false;
    for (i, a) in polygon.iter().enumerate() {
        let b = polygon[(i + 1) % polygon.len()];
        if (a[1] > p[1]) != (b[1] > p[1]) && p[0] < a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]) {
            inside = !inside;
        }
    }
    inside
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Adjacent {
    pub id: u64,
    pub same_direction: bool,
}

/// A recorded state of an obstacle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleState {
    pub time_step: u64,
    pub position: Point,
    pub orientation: f64,
    pub velocity: f64,
}

/// A static or dynamic obstacle: its shape (a group of shapes is several) and its states by time step.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioObstacle {
    pub id: u64,
    pub dynamic: bool,
    pub shapes: Vec<Shape>,
    /// The initial state, then the recorded trajectory, in time order.
    pub states: Vec<ObstacleState>,
}

impl ScenarioObstacle {
    /// Its state at `time_step`: a static obstacle is always at its initial state, a dynamic one only
    /// within its recording (CommonRoad: it has left the scenario after its last state).
    pub fn at(&self, time_step: u64) -> Option<&ObstacleState> {
        if !self.dynamic {
            return self.states.first();
        }
        let first = self.states.first()?.time_step;
        let state = self.states.get(usize::try_from(time_step.checked_sub(first)?).ok()?)?;
        (state.time_step == time_step).then_some(state)
    }
}

/// A closed interval of values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    pub start: f64,
    pub end: f64,
}

impl Interval {
    pub fn contains(&self, value: f64) -> bool {
        (self.start..=self.end).contains(&value)
    }
}

/// Where a goal lies: world shapes, or lanelets.
#[derive(Debug, Clone, PartialEq)]
pub enum GoalPosition {
    Shapes(Vec<Shape>),
    Lanelets(Vec<u64>),
}

/// One goal state: reached when every given component holds at once.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalState {
    /// Time steps, inclusive.
    pub time: (u64, u64),
    pub position: Option<GoalPosition>,
    pub orientation: Option<Interval>,
    pub velocity: Option<Interval>,
}

/// The ego's initial state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitialState {
    pub time_step: u64,
    pub position: Point,
    pub orientation: f64,
    pub velocity: f64,
    pub yaw_rate: f64,
}

/// The planning problem: from the initial state to any of the goal states.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanningProblem {
    pub id: u64,
    pub initial: InitialState,
    pub goals: Vec<GoalState>,
}

/// A scenario as planning sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// The benchmark id, e.g. `ZAM_Over-1_1`.
    pub id: String,
    /// The format version, e.g. `2020a` (it is part of a solution's benchmark id).
    pub version: String,
    /// The time step, s.
    pub dt: f64,
    pub lanelets: Vec<Lanelet>,
    pub obstacles: Vec<ScenarioObstacle>,
    pub problem: PlanningProblem,
}

impl Scenario {
    /// Reads a scenario from the text of its file, with its first planning problem.
    pub fn parse(text: &str) -> Result<Scenario, ScenarioError> {
        Self::parse_problem(text, None)
    }

    /// Reads a scenario from the text of its file, with planning problem `problem` (the first in the
    /// file without one, as commonroad-io lists them).
    pub fn parse_problem(text: &str, problem: Option<u64>) -> Result<Scenario, ScenarioError> {
        let doc = Document::parse(text).map_err(|e| {
            let pos = e.pos();
            ScenarioError { line: pos.row, path: "(document)".into(), message: format!("not well-formed XML: {e}") }
        })?;
        let root = Element::new(&doc, doc.root_element());
        if root.node.tag_name().name() != "commonRoad" {
            return Err(root.error(format!("the root element is <{}>, not <commonRoad>", root.node.tag_name().name())));
        }
        let id = root.attr("benchmarkID")?.to_string();
        let version = root.attr("commonRoadVersion")?.to_string();
        let dt = root.parse_attr::<f64>("timeStepSize")?;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(root.error(format!("timeStepSize must be a positive number, got {dt}")));
        }
        let (mut lanelets, mut obstacles, mut problems) = (Vec::new(), Vec::new(), Vec::new());
        let (mut sign_refs, mut signs) = (Vec::new(), HashMap::new());
        for child in root.children() {
            match child.name() {
                "lanelet" => {
                    let refs: Vec<u64> =
                        child.children_named("trafficSignRef").map(|r| reference(&r)).collect::<Result<_, _>>()?;
                    sign_refs.push((child, refs));
                    lanelets.push(lanelet(&child)?);
                }
                "trafficSign" => {
                    signs.insert(child.parse_attr::<u64>("id")?, max_speed(&child)?);
                }
                "obstacle" => {
                    let role = child.child("role")?.text()?;
                    match role {
                        "static" | "dynamic" => obstacles.push(obstacle(&child, role == "dynamic")?),
                        other => return Err(child.error(format!("unknown obstacle role {other:?}"))),
                    }
                }
                "staticObstacle" => obstacles.push(obstacle(&child, false)?),
                "dynamicObstacle" => obstacles.push(obstacle(&child, true)?),
                "planningProblem" => problems.push(planning_problem(&child)?),
                _ => {}
            }
        }
        if lanelets.is_empty() {
            return Err(root.error("the scenario has no lanelet".into()));
        }
        for (lanelet, (element, refs)) in lanelets.iter_mut().zip(sign_refs) {
            for r in refs {
                let sign = signs.get(&r).ok_or_else(|| element.error(format!("trafficSignRef {r}: no such sign")))?;
                lanelet.speed_limit = sign.or(lanelet.speed_limit);
            }
        }
        if problems.is_empty() {
            return Err(root.error("the scenario has no planning problem".into()));
        }
        let problem = match problem {
            None => problems.remove(0),
            Some(id) => {
                let Some(at) = problems.iter().position(|p| p.id == id) else {
                    let ids: Vec<String> = problems.iter().map(|p| p.id.to_string()).collect();
                    return Err(root.error(format!("no planning problem {id}: the file has {}", ids.join(", "))));
                };
                problems.swap_remove(at)
            }
        };
        Ok(Scenario { id, version, dt, lanelets, obstacles, problem })
    }

    pub fn lanelet(&self, id: u64) -> Option<&Lanelet> {
        self.lanelets.iter().find(|l| l.id == id)
    }
}

impl fmt::Display for Scenario {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({} lanelets, {} obstacles)", self.id, self.lanelets.len(), self.obstacles.len())
    }
}

/// An element with its document, for paths and lines in errors.
#[derive(Clone, Copy)]
struct Element<'a, 'input> {
    doc: &'a Document<'input>,
    node: Node<'a, 'input>,
}

impl<'a, 'input> Element<'a, 'input> {
    fn new(doc: &'a Document<'input>, node: Node<'a, 'input>) -> Self {
        Self { doc, node }
    }

    fn name(&self) -> &'a str {
        self.node.tag_name().name()
    }

    /// `commonRoad/lanelet[3]/leftBound`: each element named, with its position among same-named siblings
    /// (1-based) where there are several.
    fn path(&self) -> String {
        let mut parts: Vec<String> = self
            .node
            .ancestors()
            .filter(|n| n.is_element())
            .map(|n| {
                let name = n.tag_name().name();
                let same = |s: &Node| s.is_element() && s.tag_name().name() == name;
                let before = n.prev_siblings().skip(1).filter(same).count();
                let after = n.next_siblings().skip(1).filter(same).count();
                if before + after == 0 { name.to_string() } else { format!("{name}[{}]", before + 1) }
            })
            .collect();
        parts.reverse();
        parts.join("/")
    }

    fn error(&self, message: String) -> ScenarioError {
        let line = self.doc.text_pos_at(self.node.range().start).row;
        ScenarioError { line, path: self.path(), message }
    }

    fn children(&self) -> impl Iterator<Item = Element<'a, 'input>> + '_ {
        self.node.children().filter(|n| n.is_element()).map(|node| Element::new(self.doc, node))
    }

    fn children_named(&self, name: &'static str) -> impl Iterator<Item = Element<'a, 'input>> + '_ {
        self.children().filter(move |c| c.name() == name)
    }

    fn optional(&self, name: &str) -> Option<Element<'a, 'input>> {
        self.children().find(|c| c.name() == name)
    }

    fn child(&self, name: &str) -> Result<Element<'a, 'input>, ScenarioError> {
        self.optional(name).ok_or_else(|| self.error(format!("missing <{name}>")))
    }

    fn attr(&self, name: &str) -> Result<&'a str, ScenarioError> {
        self.node.attribute(name).ok_or_else(|| self.error(format!("missing attribute {name}")))
    }

    fn parse_attr<T: std::str::FromStr>(&self, name: &str) -> Result<T, ScenarioError> {
        let text = self.attr(name)?;
        text.trim().parse().map_err(|_| self.error(format!("attribute {name} is not a valid number: {text:?}")))
    }

    fn text(&self) -> Result<&'a str, ScenarioError> {
        Ok(self.node.text().map(str::trim).unwrap_or(""))
    }

    /// The element's text as a finite number.
    fn number(&self) -> Result<f64, ScenarioError> {
        let text = self.text()?;
        match text.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(self.error(format!("not a finite number: {text:?}"))),
        }
    }

    /// The element's text as a time step.
    fn step(&self) -> Result<u64, ScenarioError> {
        let text = self.text()?;
        text.parse().map_err(|_| self.error(format!("not a time step (a whole number >= 0): {text:?}")))
    }

    fn number_of(&self, name: &str) -> Result<f64, ScenarioError> {
        self.child(name)?.number()
    }

    fn point(&self) -> Result<Point, ScenarioError> {
        Ok([self.number_of("x")?, self.number_of("y")?])
    }

    /// `<exact>` as a value: an interval here is refused (this reader plans from exact states).
    fn exact(&self) -> Result<f64, ScenarioError> {
        match self.optional("exact") {
            Some(exact) => exact.number(),
            None => Err(self.error("only an <exact> value is supported here".into())),
        }
    }

    /// `<exact>` or `<intervalStart>`/`<intervalEnd>` as an interval.
    fn interval(&self) -> Result<Interval, ScenarioError> {
        if let Some(exact) = self.optional("exact") {
            let v = exact.number()?;
            return Ok(Interval { start: v, end: v });
        }
        let (start, end) = (self.number_of("intervalStart")?, self.number_of("intervalEnd")?);
        if start > end {
            return Err(self.error(format!("intervalStart {start} exceeds intervalEnd {end}")));
        }
        Ok(Interval { start, end })
    }

    /// A time as steps: exact, or an interval of whole steps.
    fn time_steps(&self) -> Result<(u64, u64), ScenarioError> {
        if let Some(exact) = self.optional("exact") {
            let t = exact.step()?;
            return Ok((t, t));
        }
        let (start, end) = (self.child("intervalStart")?.step()?, self.child("intervalEnd")?.step()?);
        if start > end {
            return Err(self.error(format!("intervalStart {start} exceeds intervalEnd {end}")));
        }
        Ok((start, end))
    }
}

fn bound(element: &Element) -> Result<Vec<Point>, ScenarioError> {
    let points = element.children_named("point").map(|p| p.point()).collect::<Result<Vec<_>, _>>()?;
    if points.len() < 2 {
        return Err(element.error(format!("a bound needs at least 2 points, got {}", points.len())));
    }
    Ok(points)
}

fn reference(element: &Element) -> Result<u64, ScenarioError> {
    element.parse_attr("ref")
}

fn adjacent(element: &Element) -> Result<Adjacent, ScenarioError> {
    let same_direction = match element.attr("drivingDir")? {
        "same" => true,
        "opposite" => false,
        other => return Err(element.error(format!("drivingDir must be \"same\" or \"opposite\", got {other:?}"))),
    };
    Ok(Adjacent { id: reference(element)?, same_direction })
}

fn lanelet(element: &Element) -> Result<Lanelet, ScenarioError> {
    let refs = |name: &'static str| element.children_named(name).map(|c| reference(&c)).collect::<Result<Vec<_>, _>>();
    Ok(Lanelet {
        id: element.parse_attr("id")?,
        left: bound(&element.child("leftBound")?)?,
        right: bound(&element.child("rightBound")?)?,
        successors: refs("successor")?,
        predecessors: refs("predecessor")?,
        adjacent_left: element.optional("adjacentLeft").map(|a| adjacent(&a)).transpose()?,
        adjacent_right: element.optional("adjacentRight").map(|a| adjacent(&a)).transpose()?,
        speed_limit: element.optional("speedLimit").map(|v| positive_number(&v)).transpose()?,
    })
}

/// Traffic-sign ids of a maximum speed: Germany's 274 (and the convention's country-neutral name), the
/// USA's R2-1.
const MAX_SPEED_SIGNS: [&str; 3] = ["274", "MAX_SPEED", "R2-1"];

/// A sign's maximum speed, m/s, when it posts one.
fn max_speed(sign: &Element) -> Result<Option<f64>, ScenarioError> {
    for element in sign.children_named("trafficSignElement") {
        if MAX_SPEED_SIGNS.contains(&element.child("trafficSignID")?.text()?) {
            return Ok(Some(positive_number(&element.child("additionalValue")?)?));
        }
    }
    Ok(None)
}

fn positive_number(element: &Element) -> Result<f64, ScenarioError> {
    let v = element.number()?;
    if v > 0.0 { Ok(v) } else { Err(element.error(format!("must be positive, got {v}"))) }
}

fn positive(element: &Element, name: &str) -> Result<f64, ScenarioError> {
    positive_number(&element.child(name)?)
}

/// The shapes under `element` (`<rectangle>`, `<circle>`, `<polygon>`); other children are ignored.
fn shapes(element: &Element) -> Result<Vec<Shape>, ScenarioError> {
    let center = |e: &Element| e.optional("center").map_or(Ok([0.0, 0.0]), |c| c.point());
    let mut shapes = Vec::new();
    for child in element.children() {
        shapes.push(match child.name() {
            "rectangle" => Shape::Rectangle {
                length: positive(&child, "length")?,
                width: positive(&child, "width")?,
                center: center(&child)?,
                orientation: child.optional("orientation").map_or(Ok(0.0), |o| o.number())?,
            },
            "circle" => Shape::Circle { radius: positive(&child, "radius")?, center: center(&child)? },
            "polygon" => {
                let vertices = bound(&child)?;
                if vertices.len() < 3 {
                    return Err(child.error(format!("a polygon needs at least 3 points, got {}", vertices.len())));
                }
                Shape::Polygon { vertices }
            }
            _ => continue,
        });
    }
    Ok(shapes)
}

fn obstacle_state(element: &Element) -> Result<ObstacleState, ScenarioError> {
    let position = element.child("position")?;
    let point = position
        .optional("point")
        .ok_or_else(|| position.error("only an exact <point> position is supported for obstacles".into()))?;
    Ok(ObstacleState {
        time_step: element.child("time")?.time_steps().and_then(|(a, b)| {
            if a == b { Ok(a) } else { Err(element.error("an obstacle state needs an exact time".into())) }
        })?,
        position: point.point()?,
        orientation: element.child("orientation")?.exact()?,
        velocity: element.optional("velocity").map_or(Ok(0.0), |v| v.exact())?,
    })
}

fn obstacle(element: &Element, dynamic: bool) -> Result<ScenarioObstacle, ScenarioError> {
    let shape = element.child("shape")?;
    let shapes = shapes(&shape)?;
    if shapes.is_empty() {
        return Err(shape.error("no <rectangle>, <circle> or <polygon>".into()));
    }
    let mut states = vec![obstacle_state(&element.child("initialState")?)?];
    if dynamic {
        if let Some(set) = element.optional("occupancySet") {
            return Err(set.error("set-based predictions are not supported: a recorded <trajectory> is".into()));
        }
        if let Some(trajectory) = element.optional("trajectory") {
            for state in trajectory.children_named("state") {
                let next = obstacle_state(&state)?;
                let last = states.last().map_or(0, |s| s.time_step);
                // A recording may begin at the initial state's own step: commonroad-io takes the initial
                // state there, and so do we.
                if states.len() == 1 && next.time_step == last {
                    continue;
                }
                if next.time_step != last + 1 {
                    return Err(state.error(format!("time step {} does not follow {last}", next.time_step)));
                }
                states.push(next);
            }
        }
    }
    Ok(ScenarioObstacle { id: element.parse_attr("id")?, dynamic, shapes, states })
}

fn goal_state(element: &Element) -> Result<GoalState, ScenarioError> {
    let position = match element.optional("position") {
        None => None,
        Some(p) => {
            let lanelets = p.children_named("lanelet").map(|l| reference(&l)).collect::<Result<Vec<_>, _>>()?;
            let shapes = shapes(&p)?;
            Some(match (shapes.is_empty(), lanelets.is_empty()) {
                (false, true) => GoalPosition::Shapes(shapes),
                (true, false) => GoalPosition::Lanelets(lanelets),
                _ => return Err(p.error("a goal position is shapes or lanelets, one of the two".into())),
            })
        }
    };
    Ok(GoalState {
        time: element.child("time")?.time_steps()?,
        position,
        orientation: element.optional("orientation").map(|o| o.interval()).transpose()?,
        velocity: element.optional("velocity").map(|v| v.interval()).transpose()?,
    })
}

fn planning_problem(element: &Element) -> Result<PlanningProblem, ScenarioError> {
    let initial = element.child("initialState")?;
    let position = initial.child("position")?;
    let point =
        position.optional("point").ok_or_else(|| position.error("the initial position must be a <point>".into()))?;
    let (time_step, end) = initial.child("time")?.time_steps()?;
    if time_step != end {
        return Err(initial.error("the initial time must be exact".into()));
    }
    let initial = InitialState {
        time_step,
        position: point.point()?,
        orientation: initial.child("orientation")?.exact()?,
        velocity: initial.child("velocity")?.exact()?,
        yaw_rate: initial.optional("yawRate").map_or(Ok(0.0), |y| y.exact())?,
    };
    let goals = element.children_named("goalState").map(|g| goal_state(&g)).collect::<Result<Vec<_>, _>>()?;
    if goals.is_empty() {
        return Err(element.error("no <goalState>".into()));
    }
    Ok(PlanningProblem { id: element.parse_attr("id")?, initial, goals })
}

#[cfg(test)]
mod tests {
    use super::*;

    const SMALL: &str = r#"<?xml version="1.0"?>
<commonRoad benchmarkID="T-1" commonRoadVersion="2020a" timeStepSize="0.1">
  <lanelet id="1">
    <leftBound><point><x>0</x><y>2</y></point><point><x>100</x><y>2</y></point></leftBound>
    <rightBound><point><x>0</x><y>-2</y></point><point><x>100</x><y>-2</y></point></rightBound>
    <successor ref="2"/>
    <adjacentLeft ref="3" drivingDir="opposite"/>
  </lanelet>
  <dynamicObstacle id="7">
    <type>car</type>
    <shape><rectangle><length>4</length><width>2</width></rectangle></shape>
    <initialState>
      <position><point><x>10</x><y>0</y></point></position>
      <orientation><exact>0</exact></orientation><time><exact>0</exact></time><velocity><exact>5</exact></velocity>
    </initialState>
    <trajectory><state>
      <position><point><x>10.5</x><y>0</y></point></position>
      <orientation><exact>0</exact></orientation><time><exact>1</exact></time><velocity><exact>5</exact></velocity>
    </state></trajectory>
  </dynamicObstacle>
  <planningProblem id="4">
    <initialState>
      <position><point><x>1</x><y>0</y></point></position>
      <orientation><exact>0</exact></orientation><time><exact>0</exact></time><velocity><exact>3</exact></velocity>
    </initialState>
    <goalState>
      <position><circle><radius>2</radius><center><x>90</x><y>0</y></center></circle></position>
      <time><intervalStart>10</intervalStart><intervalEnd>50</intervalEnd></time>
    </goalState>
  </planningProblem>
</commonRoad>"#;

    #[test]
    fn a_small_scenario_reads_whole() {
        let s = Scenario::parse(SMALL).expect("valid");
        assert_eq!((s.id.as_str(), s.version.as_str(), s.dt), ("T-1", "2020a", 0.1));
        let l = &s.lanelets[0];
        assert_eq!((l.successors.clone(), l.adjacent_left), (vec![2], Some(Adjacent { id: 3, same_direction: false })));
        let o = &s.obstacles[0];
        assert!(o.dynamic && o.states.len() == 2);
        assert_eq!(o.at(1).map(|s| s.position), Some([10.5, 0.0]));
        assert_eq!(o.at(2), None, "gone after its recording");
        assert_eq!(s.problem.id, 4);
        assert_eq!(s.problem.initial.velocity, 3.0);
        assert_eq!(s.problem.goals[0].time, (10, 50));
        assert_eq!(
            s.problem.goals[0].position,
            Some(GoalPosition::Shapes(vec![Shape::Circle { radius: 2.0, center: [90.0, 0.0] }]))
        );
    }

    #[test]
    fn a_recording_from_the_initial_step_and_a_chosen_planning_problem_are_read() {
        // The recording's first state at the initial step (as commonroad-io writes some files): the
        // initial state holds there, the recording after it.
        let from_zero = SMALL.replace(
            "<trajectory><state>",
            "<trajectory><state><position><point><x>99</x><y>0</y></point></position>\
             <orientation><exact>0</exact></orientation><time><exact>0</exact></time></state><state>",
        );
        let o = &Scenario::parse(&from_zero).expect("reads").obstacles[0];
        assert_eq!((o.at(0).map(|s| s.position), o.at(1).map(|s| s.position)), (Some([10.0, 0.0]), Some([10.5, 0.0])));

        let problem = &SMALL[SMALL.find("  <planningProblem").expect("one")..SMALL.find("</commonRoad>").expect("end")];
        let second = problem.replace("id=\"4\"", "id=\"9\"").replace("<exact>3</exact>", "<exact>6</exact>");
        let two = SMALL.replace("</commonRoad>", &format!("{second}</commonRoad>"));
        assert_eq!(Scenario::parse(&two).expect("the first").problem.id, 4);
        let nine = Scenario::parse_problem(&two, Some(9)).expect("the second");
        assert_eq!((nine.problem.id, nine.problem.initial.velocity), (9, 6.0));
        let e = Scenario::parse_problem(&two, Some(5)).expect_err("no such problem");
        assert!(e.message.contains("no planning problem 5: the file has 4, 9"), "{e}");
    }

    #[test]
    fn errors_name_the_element_and_its_line() {
        let bad = SMALL.replace("<velocity><exact>3</exact></velocity>", "<velocity><exact>fast</exact></velocity>");
        let e = Scenario::parse(&bad).expect_err("a word for a number");
        assert_eq!(e.path, "commonRoad/planningProblem/initialState/velocity/exact");
        assert_eq!(e.line, 24);
        assert!(e.to_string().contains("\"fast\""), "{e}");

        let bad = SMALL.replace("<rightBound><point><x>0</x><y>-2</y></point>", "<rightBound>");
        let e = Scenario::parse(&bad).expect_err("one point");
        assert_eq!(e.path, "commonRoad/lanelet/rightBound");

        let e = Scenario::parse(&SMALL.replace("<time><exact>1</exact>", "<time><exact>3</exact>")).expect_err("gap");
        assert!(e.path.ends_with("trajectory/state") && e.message.contains("does not follow 0"), "{e}");

        let e = Scenario::parse("<commonRoad><lanelet").expect_err("cut short");
        assert_eq!(e.path, "(document)");
        let e = Scenario::parse("<road/>").expect_err("not a scenario");
        assert!(e.message.contains("not <commonRoad>"), "{e}");
    }

    proptest::proptest! {
        /// A mutated scenario is read, and its road built, or refused with an error, never a panic.
        #[test]
        fn scenarios_never_panic(text in lap_proto::fuzz::mutated_text(&[SMALL])) {
            if let Ok(scenario) = Scenario::parse(&text) {
                let _ = crate::commonroad::road::Road::new(&scenario);
            }
        }
    }
}
