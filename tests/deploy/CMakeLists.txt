# deploy/ checks (tests/deploy/deploy_test.py, Python standard library only).
# deploy_dashboard_test: the Grafana dashboard JSON's structure and the provisioning it relies on.
# deploy_prometheus_test: a real Prometheus (Debian's prometheus package) runs
# deploy/prometheus/prometheus.yml against a real blurr-server under blurr-cli load, and every PromQL
# expression of the dashboard and of rules.yml is evaluated through its HTTP API. It exits 77 (SKIP)
# only when /usr/bin/prometheus is missing; scripts/setup installs it.
set(deploy_test_script ${CMAKE_CURRENT_SOURCE_DIR}/deploy_test.py)

add_test(NAME deploy_dashboard_test
  COMMAND /usr/bin/python3 ${deploy_test_script} dashboard --deploy_dir ${PROJECT_SOURCE_DIR}/deploy)
set_tests_properties(deploy_dashboard_test PROPERTIES TIMEOUT 30)

add_test(NAME deploy_prometheus_test
  COMMAND /usr/bin/python3 ${deploy_test_script} prometheus --deploy_dir ${PROJECT_SOURCE_DIR}/deploy
          --server $<TARGET_FILE:blurr-server> --cli $<TARGET_FILE:blurr-cli>)
set_tests_properties(deploy_prometheus_test PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 90)
