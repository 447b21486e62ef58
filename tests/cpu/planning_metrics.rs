//! Hand-derived cases for `metrics::planning`.

use opgp::eval::{ExactPlanning, PlanningRow};
use opgp::metrics::planning::*;
use opgp::shapes::{N_STEPS, PLAN_DT_S};

fn straight(v: f32, a: f32) -> [[f32; 3]; N_STEPS] {
    let mut p = [[0.0f32; 3]; N_STEPS];
    for (k, r) in p.iter_mut().enumerate() {
        let t = (k + 1) as f32 * PLAN_DT_S;
        *r = [v * t + 0.5 * a * t * t, 0.0, 0.0];
    }
    p
}

const ROUTE: [[f32; 2]; 2] = [[-10.0, 0.0], [200.0, 0.0]];

#[test]
fn displacement_errors_of_a_constant_offset_are_five() {
    let gt = straight(10.0, 0.0);
    let mut plan = gt;
    for p in plan.iter_mut() {
        p[0] += 3.0;
        p[1] += 4.0;
    }
    let (l2, ade) = displacement_errors(&plan, &gt, &[true; N_STEPS]);
    for e in l2 {
        assert!((e - 5.0).abs() < 1e-4);
    }
    assert!((ade - 5.0).abs() < 1e-4);
    // Invalid ground truth is skipped: only step 0 valid, error 5.
    let mut valid = [false; N_STEPS];
    valid[0] = true;
    let (l2, ade) = displacement_errors(&plan, &gt, &valid);
    assert!(l2.iter().all(|e| e.is_nan()) && (ade - 5.0).abs() < 1e-4);
}

#[test]
fn comfort_of_constant_acceleration_of_a_circle_and_of_a_drift() {
    // x = v t + a t²/2: second differences are exactly a, jerk 0, no lateral part.
    let c = comfort(&straight(5.0, 2.0));
    assert!((c.acc - 2.0).abs() < 1e-2 && c.jerk.abs() < 0.1, "{c:?}");
    assert!(c.lat_acc.abs() < 1e-3 && c.lat_acc_normal.abs() < 1e-3, "{c:?}");
    // Circle of radius 20 m at 10 m/s with the heading along the tangent: the acceleration's
    // normal part is v²/R = 5. DIPP's lateral acceleration is 0: each chord k → k+1 makes the
    // constant angle −Δθ/2 with θ_{k+1}, so the lateral speed is constant.
    let (r, v) = (20.0f32, 10.0f32);
    let mut plan = [[0.0f32; 3]; N_STEPS];
    for (k, p) in plan.iter_mut().enumerate() {
        let th = v * (k + 1) as f32 * PLAN_DT_S / r;
        *p = [r * th.sin(), r * (1.0 - th.cos()), th];
    }
    let c = comfort(&plan);
    assert!((c.lat_acc_normal - v * v / r).abs() < 0.1, "normal {}", c.lat_acc_normal);
    assert!(c.lat_acc < 0.05, "DIPP {}", c.lat_acc);
    assert!(c.acc < 0.2, "longitudinal {}", c.acc);
    // Drifting left at constant lateral acceleration 1.5 m/s² while the heading channel stays
    // 0 (x = 10 t, y = 0.75 t²): the lateral speed against the heading is ẏ, so DIPP's value
    // is exactly 1.5, and so is the normal component.
    let mut drift = [[0.0f32; 3]; N_STEPS];
    for (k, p) in drift.iter_mut().enumerate() {
        let t = (k + 1) as f32 * PLAN_DT_S;
        *p = [10.0 * t, 0.75 * t * t, 0.0];
    }
    let c = comfort(&drift);
    assert!((c.lat_acc - 1.5).abs() < 1e-2 && (c.lat_acc_normal - 1.5).abs() < 1e-2, "{c:?}");
}

#[test]
fn a_non_finite_plan_is_a_collision_and_off_route_and_is_not_scored() {
    let gt = straight(10.0, 0.0);
    let mut plan = gt;
    plan[7][1] = f32::NAN;
    let valid = [true; N_STEPS];
    let m = evaluate(&PlanningSample {
        plan: &plan,
        gt: &gt,
        gt_valid: &valid,
        route: &ROUTE,
        red_light_station_m: None,
        ego_size_m: [4.8, 2.0],
        collision_box_m: [5.8, 2.5],
        gt_occupancy: None,
        gt_boxes: None,
    });
    assert!(m.invalid && m.collision && m.collision_box && m.off_route && !m.gt_off_route);
    assert!(m.l2_m.iter().all(|v| v.is_nan()) && m.comfort.acc.is_nan());
    let mut a = ExactPlanning::default();
    a.add(&m);
    a.add(&evaluate(&PlanningSample { plan: &gt, ..sample_of(&gt, &valid) }));
    let r = PlanningRow::of(&a);
    assert_eq!((r.invalid_plans, r.collisions, r.collisions_box), (1, 1, 1));
    assert_eq!((r.collision_rate, r.off_route_rate_all), (Some(0.5), Some(0.5)));
    // Its errors and comfort are left out of the means, and counted as unscored.
    assert!(
        r.l2_5s == Some(0.0) && r.jerk.is_some_and(|j| j < 0.01),
        "the valid plan is the log: 0 error, no jerk"
    );
    assert_eq!(r.unscored["l2_5s"]["invalid_plan"], 1);
    assert_eq!(r.unscored["jerk"]["invalid_plan"], 1);
}

/// Every field of a `PlanningSample` on the test route, for `plan` against itself.
fn sample_of<'a>(plan: &'a [[f32; 3]; N_STEPS], valid: &'a [bool; N_STEPS]) -> PlanningSample<'a> {
    PlanningSample {
        plan,
        gt: plan,
        gt_valid: valid,
        route: &ROUTE,
        red_light_station_m: None,
        ego_size_m: [4.8, 2.0],
        collision_box_m: [5.8, 2.5],
        gt_occupancy: None,
        gt_boxes: None,
    }
}

#[test]
fn intervals_are_wilson_and_t_from_the_sums() {
    use opgp::metrics::stats::{t_interval_95, wilson_95};
    let gt = straight(10.0, 0.0);
    let valid = [true; N_STEPS];
    let mut a = ExactPlanning::default();
    // Four plans offset sideways by 0, 1, 2, 3 m (all within 5 m of the route): L2 at 5 s is
    // 0..3, mean 1.5. A 2 m wide box at y = 3.5 at step 20 meets the two outermost ones.
    for dy in [0.0f32, 1.0, 2.0, 3.0] {
        let mut plan = gt;
        for p in plan.iter_mut() {
            p[1] += dy;
        }
        let mut boxes = vec![Vec::new(); N_STEPS];
        boxes[20].push(Box2 { x: gt[20][0], y: 3.5, heading: 0.0, length: 4.0, width: 2.0 });
        let m = evaluate(&PlanningSample {
            gt: &gt,
            gt_boxes: Some(&boxes),
            ..sample_of(&plan, &valid)
        });
        assert_eq!(m.collision_box, dy >= 2.0, "dy {dy}: ego |y − 3.5| ≤ 2 overlaps");
        a.add(&m);
    }
    let r = PlanningRow::of(&a);
    assert_eq!(r.collision_rate_box, Some(0.5));
    assert_eq!(r.ci95["collision_rate_box"], wilson_95(2, 4));
    assert!((r.l2_5s.expect("scored") - 1.5).abs() < 1e-9);
    // Σx = 6, Σx² = 14 for the values 0, 1, 2, 3.
    let [lo, hi] = r.ci95["l2_5s"];
    let [wlo, whi] = t_interval_95(4, 6.0, 14.0);
    assert!((lo - wlo).abs() < 1e-6 && (hi - whi).abs() < 1e-6, "{lo} {hi} vs {wlo} {whi}");
    for (k, [lo, hi]) in &r.ci95 {
        let v = serde_json::to_value(&r).expect("json")[k.as_str()].as_f64().expect("number");
        assert!(*lo <= v + 1e-12 && v <= *hi + 1e-12, "{k}: {v} outside [{lo}, {hi}]");
    }
}

#[test]
fn off_route_is_more_than_five_metres() {
    let mut plan = straight(10.0, 0.0);
    assert!(!off_route(&plan, &ROUTE));
    plan[20][1] = 4.9;
    assert!(!off_route(&plan, &ROUTE));
    plan[20][1] = -5.1;
    assert!(off_route(&plan, &ROUTE));
    assert!((distance_to_polyline([3.0, 4.0], &[[0.0, 0.0], [0.0, 0.0]]) - 5.0).abs() < 1e-5);
}

#[test]
fn red_light_counts_passing_the_stop_station() {
    // 10 m/s for 5 s reaches 50 m: passes a line at 30 m, not one at 60 m; no light, no violation.
    let plan = straight(10.0, 0.0);
    assert!(red_light_violation(&plan, &ROUTE, Some(30.0)));
    assert!(!red_light_violation(&plan, &ROUTE, Some(60.0)));
    assert!(!red_light_violation(&plan, &ROUTE, None));
    // Stations are measured from the ego's projection, not the route start (bug 14).
    assert!((station_along(&ROUTE, [25.0, 1.0]) - 25.0).abs() < 1e-4);
}

#[test]
fn boxes_and_occupancy_collisions() {
    let a = Box2 { x: 0.0, y: 0.0, heading: 0.0, length: 4.0, width: 2.0 };
    assert!(a.overlaps(&Box2 { x: 3.9, ..a }));
    assert!(!a.overlaps(&Box2 { x: 4.1, ..a }));
    // A 2 x 2 box turned 45° reaches √2 m along x: at x = 3.3 its corner (1.89 m) is inside the
    // first box (which ends at 2 m); at x = 3.5 (2.09 m) it is not.
    let d = Box2 { x: 3.3, y: 0.0, heading: std::f32::consts::FRAC_PI_4, length: 2.0, width: 2.0 };
    assert!(a.overlaps(&d));
    assert!(!a.overlaps(&Box2 { x: 3.5, ..d }));
    // Boxes per step: an agent sitting at the plan's step 30 position.
    let plan = straight(10.0, 0.0);
    let mut boxes = vec![Vec::new(); N_STEPS];
    boxes[30].push(Box2 { x: plan[30][0] + 1.0, y: 0.5, heading: 0.3, length: 4.0, width: 2.0 });
    assert!(collides_with_boxes(&plan, [4.8, 2.0], &boxes));
    boxes[30][0].y = 5.0;
    assert!(!collides_with_boxes(&plan, [4.8, 2.0], &boxes));
    // Occupancy: a 3x3 block of pixels under the ego at t = 2 s (x = 20 m): 9 > 3 cells.
    let mut grid = vec![0.0f32; 5 * 128 * 128];
    let row = (96.0f32 - 1.6 * 20.0).round() as usize;
    for r in row - 1..=row + 1 {
        for c in 63..=65 {
            grid[128 * 128 + r * 128 + c] = 1.0;
        }
    }
    let occ = GtOccupancy { grid: &grid, min_cells: 3 };
    assert!(collides_with_occupancy(&plan, [4.8, 2.0], &occ));
    // The same block at t = 3 s is 10 m behind the ego then: no collision.
    let mut late = vec![0.0f32; 5 * 128 * 128];
    late[2 * 128 * 128..3 * 128 * 128].copy_from_slice(&grid[128 * 128..2 * 128 * 128]);
    assert!(!collides_with_occupancy(
        &plan,
        [4.8, 2.0],
        &GtOccupancy { grid: &late, min_cells: 3 }
    ));
}

#[test]
fn accumulator_rates_and_merge() {
    let gt = straight(10.0, 0.0);
    let mut off = gt;
    off[10][1] = 8.0;
    let valid = [true; N_STEPS];
    let sample = |plan: &[[f32; 3]; N_STEPS]| {
        evaluate(&PlanningSample {
            plan,
            gt: &gt,
            gt_valid: &valid,
            route: &ROUTE,
            red_light_station_m: Some(30.0),
            ego_size_m: [4.8, 2.0],
            collision_box_m: [5.8, 2.5],
            gt_occupancy: None,
            gt_boxes: None,
        })
    };
    let (m_ok, m_off) = (sample(&gt), sample(&off));
    assert!(!m_ok.off_route && m_off.off_route && m_ok.red_light && m_ok.gt_red_light);
    let mut a = ExactPlanning::default();
    a.add(&m_ok);
    let mut b = ExactPlanning::default();
    b.add(&m_off);
    b.add(&m_off);
    let mut all = a.clone();
    all.merge(&b);
    let mut seq = ExactPlanning::default();
    for m in [m_ok, m_off, m_off] {
        seq.add(&m);
    }
    assert_eq!(all, seq);
    let r = PlanningRow::of(&all);
    assert!(
        (r.off_route_rate_all.expect("scenes") - 2.0 / 3.0).abs() < 1e-9
            && (r.off_route_rate.expect("scenes") - 2.0 / 3.0).abs() < 1e-9
    );
    // Every ground truth runs the light, so the relative red-light rate has no denominator:
    // no rate (null), not 0, and no interval.
    assert_eq!((r.red_light_rate_all, r.red_light_rate), (Some(1.0), None));
    assert!(r.ci("red_light_rate").is_none() && r.ci("red_light_rate_all").is_some());
}

#[test]
fn first_box_contact_tells_a_follower_driving_in_from_one_the_plan_drove_into() {
    // The plan drives at 5 m/s (ego 4.8 x 2.0: rear bumper 2.4 m behind its centre).
    let plan = straight(5.0, 0.0);
    let size = [4.8, 2.0];
    let car = |x: f32| Box2 { x, y: 0.2, heading: 0.0, length: 4.5, width: 1.9 };
    let row = |boxes: &[Vec<Box2>]| {
        let m = evaluate(&PlanningSample {
            gt_boxes: Some(boxes),
            gt_occupancy: None,
            ..sample_of(&plan, &[true; N_STEPS])
        });
        (m.collision_box, m.collision_box_rear_end)
    };
    // A follower at 7 m/s from 7 m behind the ego's centre: its front (centre + 2.25 m) meets
    // the ego's rear (centre − 2.4 m) when 7 − 2·t = 4.65, at t = 1.175 s, step 11 (t = 1.2 s).
    let follower: Vec<Vec<Box2>> = (0..N_STEPS)
        .map(|k| vec![car(plan[k][0] - 7.0 + 2.0 * (k + 1) as f32 * PLAN_DT_S)])
        .collect();
    let c = first_box_contact(&plan, size, &follower).expect("the follower reaches the ego");
    assert_eq!(c, BoxContact { step: 11, rear_end: true });
    assert_eq!(row(&follower), (true, true));
    // Later it is deep inside the ego box (centre ahead of the rear bumper): still the
    // follower's contact, the first one decides.
    assert!(follower[40][0].x - plan[40][0] > -2.4);
    // A car standing 20 m ahead: the plan's front (centre + 2.4) meets its rear (17.75 m)
    // when 5·t + 2.4 ≥ 17.75, at t = 3.07 s, step 30 (t = 3.1 s): the plan's fault.
    let standing: Vec<Vec<Box2>> = (0..N_STEPS).map(|_| vec![car(20.0)]).collect();
    let c = first_box_contact(&plan, size, &standing).expect("the plan reaches the car");
    assert_eq!(c, BoxContact { step: 30, rear_end: false });
    assert_eq!(row(&standing), (true, false));
    // Both at the follower's first step: one box ahead of the rear bumper makes it the
    // plan's contact.
    let mut both = follower.clone();
    both[11].push(car(plan[11][0] + 3.0));
    assert_eq!(first_box_contact(&plan, size, &both).map(|c| c.rear_end), Some(false));
    let none: Vec<Vec<Box2>> = vec![Vec::new(); N_STEPS];
    assert_eq!(row(&none), (false, false));
    // The report leaves the rear-end contacts out of the at-fault rate.
    let mut acc = ExactPlanning::default();
    for boxes in [&follower, &standing, &none] {
        acc.add(&evaluate(&PlanningSample {
            gt_boxes: Some(boxes),
            ..sample_of(&plan, &[true; N_STEPS])
        }));
    }
    let r = PlanningRow::of(&acc);
    assert_eq!((r.collisions_box, r.collisions_box_rear_end), (2, 1));
    assert_eq!(r.collision_rate_box_at_fault, Some(1.0 / 3.0));
}
